"""The built-in LiDAR drive simulator (numpy in, dataclasses out; no file formats, no CLI).

* :mod:`.trajectory` - ground-truth LiDAR trajectories: presets and the real KITTI ones;
* :mod:`.layout` - the scene kinds and their road cross-sections, labels and materials;
* :mod:`.scene` - procedural worlds (urban, suburban, corridor, highway) laid along a
  trajectory, with moving vehicles; :mod:`.ray_cast` casts rays into them with Open3D;
* :mod:`.sensor` - a Velodyne HDL-64E with a rolling sweep, noise, dropouts and intensity;
* :mod:`.drive` - the three together, scan by scan, deterministic for a seed.

>>> from inaf_batch.sim import DriveConfig, SimulatedDrive
>>> drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(0, 150), seed=1))
>>> scans = list(drive.scans())
"""

from importlib import import_module
from typing import Any

# Imported on first use, so that a name that needs no geometry (a scene kind, a label) does not
# load Open3D's ray caster with the scene module.
_HOME = {
    **dict.fromkeys(("DriveConfig", "SimulatedDrive", "frame_rng"), "drive"),
    **dict.fromkeys(("LABELS", "LAYOUTS", "SCENE_KINDS", "SEMANTIC_KITTI", "Label", "RayHits", "SceneConfig"), "layout"),
    "Scene": "scene",
    **dict.fromkeys(("HDL64_ELEVATIONS_DEG", "Hdl64Config", "SimScan", "simulate_scan"), "sensor"),
    **dict.fromkeys(("KITTI_TR", "PRESETS", "Trajectory", "kitti", "parse", "preset"), "trajectory"),
}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f".{_HOME[name]}", __name__), name)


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
