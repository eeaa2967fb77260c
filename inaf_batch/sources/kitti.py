"""KITTI odometry folders: ``sequences/NN/velodyne/*.bin`` (float32 x, y, z, intensity),
``calib.txt`` (Tr: velodyne -> left camera; identity when absent), ``times.txt`` (10 Hz when
absent) and ``poses/NN.txt`` (ground truth of the left camera, optional)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from inaf_batch.errors import InputError
from inaf_batch.io.trajectories import read_trajectory
from inaf_batch.sources.base import FrameSelection, Scan

POINT_BYTES = 16  # float32 x, y, z, intensity
DEFAULT_PERIOD_S = 0.1


@dataclass(frozen=True)
class KittiLayout:
    """Where the files of one sequence are."""

    sequence: str
    sequence_dir: Path
    poses_file: Path | None

    @property
    def velodyne_dir(self) -> Path:
        return self.sequence_dir / "velodyne"


def locate(input_path: Path, sequence: str | None) -> KittiLayout:
    """Accept a KITTI root (with ``sequences/`` and ``poses/``) plus a sequence, or one sequence
    folder (its ground truth is looked for in ``../../poses/NN.txt`` or a ``poses.txt`` beside it)."""
    path = Path(input_path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if (path / "sequences").is_dir():
        available = sorted(p.name for p in (path / "sequences").iterdir() if (p / "velodyne").is_dir())
        if sequence is None:
            if len(available) != 1:
                raise InputError(path, f"a KITTI root: choose a sequence with --sequence (found: {', '.join(available) or 'none'})")
            sequence = available[0]
        seq_dir = path / "sequences" / sequence
        if not (seq_dir / "velodyne").is_dir():
            raise InputError(seq_dir, f"no such sequence with a velodyne/ folder (found: {', '.join(available) or 'none'})")
        poses = path / "poses" / f"{sequence}.txt"
        return KittiLayout(sequence, seq_dir, poses if poses.is_file() else None)
    if path.name == "velodyne" and path.is_dir():
        path = path.parent
    if (path / "velodyne").is_dir():
        if sequence is not None and sequence != path.name:
            raise InputError(path, f"is sequence {path.name}, not {sequence}")
        candidates = [path.parent.parent / "poses" / f"{path.name}.txt", path / "poses.txt"]
        poses = next((c for c in candidates if c.is_file()), None)
        return KittiLayout(path.name, path, poses)
    raise InputError(path, "not a KITTI odometry folder (expected sequences/NN/velodyne/ or velodyne/)")


def _read_text(path: Path) -> str:
    """A small text file of the sequence; bytes that are not UTF-8 are the user's file, not our bug."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not a text file (byte {exc.start} is not UTF-8)") from None
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None


def read_calib(path: Path) -> np.ndarray:
    """Tr (velodyne -> left camera) as 4x4; the other projection lines are not needed here."""
    lines = _read_text(path).splitlines()
    for number, line in enumerate(lines, start=1):
        key, _, values = line.partition(":")
        if key.strip() not in ("Tr", "Tr_velo_to_cam"):
            continue
        try:
            numbers = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            raise InputError(path, "Tr has a value that is not a number", line=number) from None
        if numbers.size != 12 or not np.all(np.isfinite(numbers)):
            raise InputError(path, f"Tr needs 12 finite numbers, found {numbers.size}", line=number)
        tr = np.eye(4)
        tr[:3, :4] = numbers.reshape(3, 4)
        with np.errstate(all="ignore"):  # huge values overflow the determinant: an error below, not a warning on stderr
            det = np.linalg.det(tr[:3, :3])
        if not abs(det - 1.0) <= 1e-3:  # written so that a NaN determinant fails too
            raise InputError(path, "Tr's rotation is not a rotation (determinant is not 1)", line=number)
        return tr
    raise InputError(path, "no 'Tr:' line (velodyne -> camera transform)")


def read_times(path: Path, expected: int) -> np.ndarray:
    stamps = []
    for number, line in enumerate(_read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        try:
            value = float(line)
        except ValueError:
            raise InputError(path, f"'{line.strip()[:40]}' is not a time in seconds", line=number) from None
        if not np.isfinite(value):
            raise InputError(path, "time is not finite", line=number)
        stamps.append(value)
    if len(stamps) != expected:
        raise InputError(path, f"has {len(stamps)} times for {expected} scans")
    return np.asarray(stamps, dtype=np.float64)


def read_bin(path: Path) -> np.ndarray:
    """One scan as (N, 4) float32; a size that is not a whole number of points is an error."""
    try:
        size = path.stat().st_size
        if size == 0:
            raise InputError(path, "empty scan (0 bytes)")
        if size % POINT_BYTES:
            raise InputError(path, f"size {size} bytes is not a multiple of {POINT_BYTES} (float32 x, y, z, intensity)")
        return np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    except OSError as exc:  # a folder or a dangling link named *.bin, an unreadable file
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None


class KittiSource:
    """One KITTI sequence, optionally restricted to a range of frames."""

    gt_frame = "camera"

    def __init__(self, input_path: Path | str, sequence: str | None = None, frames: FrameSelection = FrameSelection()) -> None:
        self.layout = locate(Path(input_path), sequence)
        self.selection = frames
        self._all_bins = sorted(self.layout.velodyne_dir.glob("*.bin"))
        if not self._all_bins:
            raise InputError(self.layout.velodyne_dir, "no scans (*.bin)")
        self._index = self.selection.indices(len(self._all_bins))
        if len(self._index) == 0:
            raise InputError(self.layout.velodyne_dir, f"--frames {self.selection} selects no scan of {len(self._all_bins)}")

    @property
    def name(self) -> str:
        return f"kitti-{self.layout.sequence}"

    @property
    def bins(self) -> list[Path]:
        return [self._all_bins[i] for i in self._index]

    @property
    def frame_ids(self) -> np.ndarray:
        return np.asarray(list(self._index), dtype=np.int32)

    @cached_property
    def stamps(self) -> np.ndarray:
        times = self.layout.sequence_dir / "times.txt"
        if times.is_file():
            all_stamps = read_times(times, len(self._all_bins))
        else:
            all_stamps = np.arange(len(self._all_bins), dtype=np.float64) * DEFAULT_PERIOD_S
        return all_stamps[self._index.start : self._index.stop]

    @cached_property
    def sensor_to_gt(self) -> np.ndarray:
        calib = self.layout.sequence_dir / "calib.txt"
        return read_calib(calib) if calib.is_file() else np.eye(4)

    @cached_property
    def gt_poses(self) -> np.ndarray | None:
        if self.layout.poses_file is None:
            return None
        poses = read_trajectory(self.layout.poses_file, "kitti").poses
        if len(poses) != len(self._all_bins):
            raise InputError(self.layout.poses_file, f"has {len(poses)} poses for {len(self._all_bins)} scans")
        return poses[self._index.start : self._index.stop]

    @property
    def dropped_nonfinite(self) -> int:
        """Always 0: a .bin is read whole, and ingest drops its non-finite points itself."""
        return 0

    def validate(self) -> None:
        """Read the small files now, so a bad one fails before any scan is processed."""
        _ = self.stamps, self.sensor_to_gt, self.gt_poses

    def fingerprint(self) -> str:
        """Names, sizes and modification times of every file the run reads, and the selection."""
        digest = hashlib.sha256(f"kitti|{self.layout.sequence}|{self.selection}".encode())
        extras = [self.layout.sequence_dir / "calib.txt", self.layout.sequence_dir / "times.txt"]
        if self.layout.poses_file is not None:
            extras.append(self.layout.poses_file)
        for path in [*self._all_bins, *extras]:
            if path.is_file():
                stat = path.stat()
                digest.update(f"{path.name}|{stat.st_size}|{stat.st_mtime_ns}\n".encode())
        return digest.hexdigest()

    def scans(self) -> Iterator[Scan]:
        for frame, stamp, path in zip(self.frame_ids, self.stamps, self.bins):
            yield Scan(frame=int(frame), stamp=float(stamp), points=read_bin(path))


def estimate_sweep_channels(points: np.ndarray, period_s: float = DEFAULT_PERIOD_S) -> tuple[np.ndarray, np.ndarray]:
    """KITTI's .bin scans carry no per-point time or ring. Estimated from each point's azimuth (a
    clockwise sweep, one period a turn) and elevation (64 bins over the HDL-64E's 26.9 degrees),
    for writing real scans into ROS layouts that need both. Times lie in [0, period)."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    elevation = np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1))
    ring = np.clip(np.round((elevation + 0.43) / 0.0077), 0, 63).astype(np.uint16)
    return ((np.pi - azimuth) / (2 * np.pi) * period_s).astype(np.float32), ring
