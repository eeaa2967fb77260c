"""What every source (KITTI folder, MCAP, bags) offers the ingest stage: scans in order, their
stamps, optional ground truth and the transform from the sensor to the ground truth's frame."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Scan:
    frame: int
    stamp: float
    points: np.ndarray  # (N, 4) float32: x, y, z, intensity in the sensor frame
    point_time: np.ndarray | None = None  # (N,) float32 seconds since stamp, when the source has it


@dataclass(frozen=True)
class FrameSelection:
    """``A:B`` as a Python slice over the source's frames (B exclusive, either side optional)."""

    start: int | None = None
    stop: int | None = None

    @classmethod
    def parse(cls, text: str | None) -> "FrameSelection":
        if not text:
            return cls()
        parts = text.split(":")
        if len(parts) != 2:
            raise ValueError(f"'{text}' is not of the form A:B")
        start, stop = (int(p) if p.strip() else None for p in parts)
        if (start is not None and start < 0) or (stop is not None and stop < 0):
            raise ValueError(f"'{text}': frame numbers must not be negative")
        return cls(start, stop)

    def indices(self, count: int) -> range:
        return range(count)[slice(self.start, self.stop)]

    def __str__(self) -> str:
        return f"{'' if self.start is None else self.start}:{'' if self.stop is None else self.stop}"


class Source(Protocol):
    """A drive. `scans()` yields one scan at a time, never the whole drive."""

    @property
    def name(self) -> str: ...

    @property
    def frame_ids(self) -> np.ndarray: ...  # the selected frames' original numbers

    @property
    def stamps(self) -> np.ndarray: ...

    @property
    def gt_poses(self) -> np.ndarray | None: ...  # (N, 4, 4) in the ground truth's frame

    @property
    def sensor_to_gt(self) -> np.ndarray: ...  # 4x4: sensor frame -> ground-truth frame (KITTI Tr)

    @property
    def gt_frame(self) -> str: ...

    @property
    def dropped_nonfinite(self) -> int: ...  # non-finite points the reader itself dropped so far (ROS decoders)

    def validate(self) -> None: ...  # reads the small files now, so that bad input fails before any scan

    def fingerprint(self) -> str: ...

    def scans(self) -> Iterator[Scan]: ...
