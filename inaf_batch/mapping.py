"""A global point map built scan by scan: one point per voxel (the first seen), so memory grows
with the mapped volume, not with the number of scans."""

from __future__ import annotations

import numpy as np

_OFFSET = 1 << 20  # voxel indices shifted to be non-negative, 21 bits an axis


class VoxelMap:
    def __init__(self, voxel: float) -> None:
        if voxel <= 0:
            raise ValueError("voxel must be positive")
        self.voxel = float(voxel)
        self._keys = np.zeros(0, dtype=np.int64)  # sorted
        self._chunks: list[np.ndarray] = []

    def _keys_of(self, xyz: np.ndarray) -> np.ndarray:
        index = np.floor(xyz / self.voxel).astype(np.int64) + _OFFSET
        return (index[:, 0] << 42) | (index[:, 1] << 21) | index[:, 2]

    def add(self, points: np.ndarray, pose: np.ndarray) -> int:
        """Insert (N, 4) sensor-frame points (x, y, z, intensity) at ``pose``; returns how many new voxels."""
        world = points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        keys = self._keys_of(world)
        keys, first = np.unique(keys, return_index=True)  # one per voxel within the scan
        fresh = ~np.isin(keys, self._keys, assume_unique=True)
        if not fresh.any():
            return 0
        self._keys = np.union1d(self._keys, keys[fresh])
        rows = first[fresh]
        self._chunks.append(np.column_stack([world[rows], points[rows, 3]]).astype(np.float32))
        return int(fresh.sum())

    def points(self) -> np.ndarray:
        """(M, 4) float32 x, y, z, intensity."""
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, 4), np.float32)
