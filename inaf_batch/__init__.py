"""inaf-batch: LiDAR SLAM batch processing as a DAG of cached stages.

    import inaf_batch
    result = inaf_batch.run("kitti_root", sequence="00", pipeline="icp", out="out/00")
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["run", "plan_run", "open_source", "RunResult", "__version__"]


def __getattr__(name: str) -> Any:
    # Lazy, so `inaf-batch --help` and the algorithm modules do not pay for the whole stack.
    if name in ("run", "plan_run", "open_source", "RunResult"):
        from inaf_batch import api

        return getattr(api, name)
    raise AttributeError(name)
