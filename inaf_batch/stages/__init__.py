"""One thin module per stage, wiring the algorithm modules to the engine. ``STAGES`` is the
registry a run plans with: every stage a pipeline may name, and nothing registers itself."""

from inaf_batch.engine.dag import Stage
from inaf_batch.stages import alignment, backend, dl_pe, fusion, icp_qe, ingest, loops, map, map_scans, metrics, odometry, range_image

STAGES: dict[str, Stage] = {
    module.STAGE.name: module.STAGE
    for module in (ingest, icp_qe, alignment, range_image, dl_pe, fusion, odometry, loops, backend, map_scans, map, metrics)
}
