"""inaf-batch: LiDAR SLAM batch processing as a DAG of cached stages."""

from __future__ import annotations

__version__ = "0.1.0"
