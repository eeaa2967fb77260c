"""Which source a path is, guessed from the path alone (no file is opened to guess):

- a folder with ``sequences/`` or ``velodyne/`` (or a ``velodyne`` folder) -> ``KittiSource``;
- ``*.mcap`` -> ``McapSource``;
- ``*.bag`` -> ``Bag1Source``; a list of ``*.bag`` -> ``Bag1Source`` over all of them;
- a folder with ``metadata.yaml`` (or that ``metadata.yaml`` itself) -> ``Bag2Source``;
- a folder of ``*.bag`` files -> ``Bag1Source`` over all of them (one drive, merged by time);
- anything else -> InputError.

``sequence`` is for KITTI inputs only, ``topic`` and ``gt_topic`` for ROS logs only: given to the
other kind they are an error rather than silently ignored."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from inaf_batch.errors import InputError
from inaf_batch.sources.base import FrameSelection, Source

UNKNOWN = "not a KITTI folder, .mcap, .bag or ROS 2 bag folder"


def _kind(path: Path) -> str:
    if path.is_dir():
        if (path / "sequences").is_dir() or (path / "velodyne").is_dir() or (path.name == "velodyne" and any(path.glob("*.bin"))):
            return "kitti"
        if (path / "metadata.yaml").is_file():
            return "bag2"
        if any(p.suffix == ".bag" and p.is_file() for p in path.iterdir()):
            return "bag1"
        mcaps = [p.name for p in path.iterdir() if p.suffix == ".mcap"]
        if mcaps:
            raise InputError(path, f"{UNKNOWN} (it holds {len(mcaps)} .mcap file(s) but no metadata.yaml: pass one .mcap file)")
        raise InputError(path, UNKNOWN)
    if path.suffix == ".mcap":
        return "mcap"
    if path.suffix == ".bag":
        return "bag1"
    if path.name == "metadata.yaml":
        return "bag2"
    if path.suffix == ".db3" and (path.parent / "metadata.yaml").is_file():
        return "bag2"
    raise InputError(path, UNKNOWN)


def open_source(
    path: Path | str | Sequence[Path | str],
    sequence: str | None = None,
    topic: str | None = None,
    gt_topic: str | None = None,
    frames: FrameSelection = FrameSelection(),
) -> Source:
    """The source at ``path`` (a path, or a list of ROS 1 bags of one drive)."""
    from inaf_batch.sources.kitti import KittiSource
    from inaf_batch.sources.rosbag import Bag1Source, Bag2Source, McapSource

    if not isinstance(path, (str, Path)):
        paths = [Path(p) for p in path]
        if len(paths) == 1:
            return open_source(paths[0], sequence, topic, gt_topic, frames)
        if not paths:
            raise InputError("(no input)", "no input path given")
        not_bags = [p for p in paths if p.suffix != ".bag"]
        if not_bags:
            raise InputError(not_bags[0], "several inputs must all be ROS 1 bags (*.bag) of one drive")
        kind = "bag1"
        where: Path = paths[0]
    else:
        where = Path(path)
        if not where.exists():
            raise InputError(where, "no such file or folder")
        kind = _kind(where)
        paths = [where]

    if kind == "kitti":
        for option, value in (("--topic", topic), ("--gt-topic", gt_topic)):
            if value is not None:
                raise InputError(where, f"{option} is for ROS logs; this is a KITTI folder")
        return KittiSource(where, sequence, frames)
    if sequence is not None:
        raise InputError(where, "--sequence is for KITTI folders; this is a ROS log (use --topic to pick the clouds)")
    if kind == "mcap":
        return McapSource(where, topic, gt_topic, frames)
    if kind == "bag2":
        return Bag2Source(where, topic, gt_topic, frames)
    return Bag1Source(paths if len(paths) > 1 else where, topic, gt_topic, frames)
