"""A whole simulated drive: trajectory + scene + sensor, scan by scan, deterministic.

>>> drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(0, 150), seed=1))
>>> for scan in drive.scans():           # one SimScan at a time
...     scan.points, scan.pose

``DriveConfig.seed`` seeds everything: the preset trajectory (a KITTI one is fixed), the scene
(mixed with ``SceneConfig.seed``) and each frame's sensor noise, whose generator is seeded from
``(seed, frame number)`` so that any frame can be regenerated alone (:meth:`SimulatedDrive.scan`)
bit-identically. The scene is built once along the drive's trajectory (so the world depends on
the frame range too); its road lies ``sensor.mount_height`` below the LiDAR.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from .layout import SceneConfig
from .scene import Scene
from .sensor import Hdl64Config, SimScan, simulate_scan
from .trajectory import Trajectory, parse

__all__ = ["DriveConfig", "SimulatedDrive", "frame_rng"]

_FRAME_STREAM = 0x5CA9  # distinguishes the per-frame stream from other uses of the seed


@dataclass(frozen=True)
class DriveConfig:
    trajectory: str = "loop"  # a preset name or "kitti:NN"
    frames: tuple[int, int | None] = (0, None)  # frame numbers start..stop-1
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    sensor: Hdl64Config = field(default_factory=Hdl64Config)


def frame_rng(seed: int, frame: int) -> np.random.Generator:
    """The sensor-noise generator of one frame (independent of every other frame)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(frame), _FRAME_STREAM])


class SimulatedDrive:
    """Builds the trajectory and the scene once; simulates scans on demand."""

    def __init__(self, config: DriveConfig = DriveConfig()) -> None:
        self.config = config
        # the scans follow each other at the sensor's rate: a 20 Hz drive has them 0.05 s apart
        self.trajectory: Trajectory = parse(config.trajectory, config.frames, config.seed, config.sensor.rate_hz)
        self.scene_config = replace(
            config.scene,
            seed=(int(config.seed) * 1_000_003 + int(config.scene.seed)) & 0x7FFFFFFF,
            mount_height=config.sensor.mount_height,
        )
        self.scene: Scene = Scene.along(self.trajectory, self.scene_config)
        self._index = {int(f): i for i, f in enumerate(self.trajectory.frames)}

    def __len__(self) -> int:
        return len(self.trajectory)

    @property
    def frames(self) -> np.ndarray:
        return self.trajectory.frames

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) ground-truth LiDAR poses at the scan stamps."""
        return self.trajectory.poses

    def scan(self, frame: int) -> SimScan:
        """The scan of source frame number ``frame`` (bit-identical to the one from scans())."""
        try:
            i = self._index[int(frame)]
        except KeyError:
            raise IndexError(f"frame {frame} is not in this drive ({self.frames[0]}..{self.frames[-1]})") from None
        return simulate_scan(self.scene, self.trajectory, i, self.config.sensor, frame_rng(self.config.seed, frame))

    def scans(self) -> Iterator[SimScan]:
        for f in self.trajectory.frames:
            yield self.scan(int(f))

    def motion_compensated(self, scan: SimScan) -> SimScan:
        """``scan`` with every point moved from the LiDAR frame of its capture time into the one at
        the stamp, by the true motion during the sweep, and its point times zeroed. KITTI
        odometry's scans come so: its readme says the sweep's egomotion "has been eliminated ... by
        compensating for the egomotion", so a KITTI folder of raw sweeps would hand every reader a
        smear that real KITTI does not have."""
        times, column = np.unique(scan.point_time, return_inverse=True)  # one time per firing column
        at_stamp = np.linalg.inv(self.trajectory.interpolate(np.array([scan.stamp]))[0])
        moves = at_stamp[None] @ self.trajectory.interpolate(scan.stamp + times.astype(np.float64))
        xyz = scan.points[:, :3].astype(np.float64)
        moved = np.einsum("nij,nj->ni", moves[column, :3, :3], xyz) + moves[column, :3, 3]
        points = scan.points.copy()
        points[:, :3] = moved
        return replace(scan, points=points, point_time=np.zeros_like(scan.point_time))
