"""One thin module per stage, wiring the algorithm modules to the DAG. Importing this package
registers them all."""

from inaf_batch.stages import alignment, dl_pe, fusion, icp_qe, ingest, metrics, odometry, range_image  # noqa: F401
