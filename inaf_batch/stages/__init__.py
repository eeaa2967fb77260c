"""One thin module per stage, wiring the algorithm modules to the DAG. Importing this package
registers them all."""

from inaf_batch.stages import icp_qe, ingest, metrics, odometry  # noqa: F401
