"""One thin module per stage, wiring the algorithm modules to the DAG. Importing this package
registers them all."""

from inaf_batch.stages import alignment, backend, dl_pe, fusion, icp_qe, ingest, loops, map, map_scans, metrics, odometry, range_image  # noqa: F401
