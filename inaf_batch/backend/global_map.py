"""A global point map built scan by scan: one point per voxel (the first seen), so memory grows
with the mapped volume, not with the number of scans. New voxels are merged into the map every
``merge_every`` scans, so the sorted set of occupied voxels is rebuilt dozens of times a drive,
not once a scan.

It is not ICP's local map (``registration.voxel_map.VoxelHashMap``), though both keep points by
voxel: that one holds several points a voxel with their normals and a KD-tree for
correspondences, and forgets what lies behind the car; this one keeps one point a voxel of the
whole drive and answers no queries, so it needs neither."""

from __future__ import annotations

import numpy as np

from inaf_batch.registration.voxel_map import voxel_first_indices

_OFFSET = 1 << 20  # voxel indices shifted to be non-negative, 21 bits an axis


class VoxelMap:
    def __init__(self, voxel: float, merge_every: int = 32) -> None:
        if voxel <= 0 or merge_every < 1:
            raise ValueError("voxel must be positive and merge_every at least 1")
        self.voxel = float(voxel)
        self.merge_every = merge_every
        self._keys = np.zeros(0, dtype=np.int64)  # sorted, the merged voxels
        self._chunks: list[np.ndarray] = []
        self._pending: list[np.ndarray] = []  # world x, y, z, intensity of the scans not merged yet

    def _keys_of(self, xyz: np.ndarray) -> np.ndarray:
        index = np.floor(xyz * (1.0 / self.voxel)).astype(np.int64) + _OFFSET
        return (index[:, 0] << 42) | (index[:, 1] << 21) | index[:, 2]

    def add(self, points: np.ndarray, pose: np.ndarray) -> None:
        """Insert (N, 4) sensor-frame points (x, y, z, intensity) at ``pose``."""
        # float32 keeps 0.1 mm at 1 km from the start, far below any voxel
        world = points[:, :3] @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
        self._pending.append(np.column_stack([world, points[:, 3]]))
        if len(self._pending) >= self.merge_every:
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        rows = np.concatenate(self._pending)
        self._pending = []
        # the earliest scan's point per voxel (the same cells as _keys_of), then their keys in order
        first = voxel_first_indices(rows[:, :3], self.voxel)
        keys = self._keys_of(rows[first, :3])
        by_key = np.argsort(keys)  # the keys are distinct
        keys, first = keys[by_key], first[by_key]
        # voxels the map already holds keep their point; binary search, not np.isin / union1d,
        # which hash or re-sort the whole map at every merge
        at = np.searchsorted(self._keys, keys)
        known = at < len(self._keys)
        known[known] = self._keys[at[known]] == keys[known]
        fresh = ~known
        self._keys = np.insert(self._keys, at[fresh], keys[fresh])  # still sorted
        self._chunks.append(rows[np.sort(first[fresh])])

    def points(self) -> np.ndarray:
        """(M, 4) float32 x, y, z, intensity."""
        self._merge()
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, 4), np.float32)
