"""The cached scans deskewed by the odometry, for the stages that read scans after it (loops,
map_scans). Its own module, not in `tables`: every stage reads `tables`, and only these two
depend on the deskewing code (a cache key covers the modules a stage imports)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from inaf_batch.engine.cache import CacheEntry
from inaf_batch.registration.deskew import constant_velocity, deskew, sweep_motions
from inaf_batch.engine.tables import iter_points


def iter_deskewed_points(entry: CacheEntry, poses: np.ndarray, with_intensity: bool = False,
                         select: Callable[[np.ndarray], np.ndarray] | None = None) -> Iterator[tuple[int, float, np.ndarray, np.ndarray | None]]:
    """``iter_points`` with every scan that has point times moved into the sensor frame at its
    stamp, by the velocity the odometry ``poses`` (one per scan, in order) and the scans' stamps
    give its sweep. ``select`` (points -> indices) keeps only those points, chosen by their
    captured positions, before the deskew: cheaper than deskewing a whole scan to thin it."""
    stamps = entry.read_table(columns=["stamp"]).column("stamp").to_numpy()
    motions, intervals = sweep_motions(poses, stamps)
    for index, (frame, stamp, points, point_time) in enumerate(iter_points(entry, with_intensity)):
        if select is not None:
            keep = select(points)
            points, point_time = points[keep], (point_time[keep] if point_time is not None else None)
        if point_time is not None:
            velocity = constant_velocity(motions[index], intervals[index], point_time)
            xyz = deskew(points, point_time, velocity, dtype=points.dtype.type)
            points = np.concatenate([xyz, points[:, 3:]], axis=1) if with_intensity else xyz
        yield frame, stamp, points, point_time
