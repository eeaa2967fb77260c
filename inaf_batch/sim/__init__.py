"""The built-in LiDAR drive simulator (numpy in, dataclasses out; no file formats, no CLI).

* :mod:`.trajectory` - ground-truth LiDAR trajectories: presets and the real KITTI ones;
* :mod:`.scene` - procedural worlds (urban, suburban, corridor, highway) laid along a
  trajectory, ray-cast with Open3D, with moving vehicles;
* :mod:`.sensor` - a Velodyne HDL-64E with a rolling sweep, noise, dropouts and intensity;
* :mod:`.drive` - the three together, scan by scan, deterministic for a seed.

>>> from inaf_batch.sim import DriveConfig, SimulatedDrive
>>> drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(0, 150), seed=1))
>>> scans = list(drive.scans())
"""

from .drive import DriveConfig, SimulatedDrive, frame_rng
from .scene import LABELS, LAYOUTS, SCENE_KINDS, Label, RayHits, Scene, SceneConfig
from .sensor import HDL64_ELEVATIONS_DEG, Hdl64Config, SimScan, simulate_scan
from .trajectory import KITTI_TR, PRESETS, Trajectory, kitti, parse, preset

__all__ = [
    "DriveConfig",
    "HDL64_ELEVATIONS_DEG",
    "Hdl64Config",
    "KITTI_TR",
    "LABELS",
    "LAYOUTS",
    "Label",
    "PRESETS",
    "RayHits",
    "SCENE_KINDS",
    "Scene",
    "SceneConfig",
    "SimScan",
    "SimulatedDrive",
    "Trajectory",
    "frame_rng",
    "kitti",
    "parse",
    "preset",
    "simulate_scan",
]
