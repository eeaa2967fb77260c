"""World-frame local map for scan-to-map ICP: a bounded voxel hash with normals.

The map is a flat set of world points kept **sorted by a 63-bit voxel key**,
so every operation is a vectorised numpy pass (sort-merge / mask / take)
instead of a per-point hash-table walk:

* key = coarse voxel (``voxel_size``, 3 x 18 bits, wrapping) followed by a
  sub-cell index inside that voxel (``S x S x S`` sub-cells with
  ``S = round(sqrt(max_points_per_voxel))``).  A sub-cell holds at most one
  point, a voxel at most ``max_points_per_voxel`` points, the first ones to
  arrive win (KISS-ICP's "minimum spacing inside a voxel" rule, quantised).
* Points farther than ``max_distance`` from the current sensor position are
  dropped on every update, so the map stays bounded.
* One ``scipy.spatial.cKDTree`` over the map is built per map update
  (:meth:`VoxelHashMap.prepare`); it serves every correspondence search of
  the next frame and the normal estimation.
* Normals are estimated **lazily, once per point**: the first time a search
  returns a point whose normal is pending, its ``normal_neighbors`` nearest
  map points within ``normal_radius`` give a covariance whose smallest
  eigenvector is the normal (closed-form 3x3 eigen-solver, vectorised).  Only
  the ~1.5k points per KITTI frame that actually get matched pay for it.  A
  point whose neighbourhood is not planar (line-like, e.g. a lone ring
  segment on far ground that later scans will complete, or scattered) stays
  pending and is retried after later updates, ``normal_retries`` times at
  most, then is marked as having no normal and never matched.

Everything here is deterministic: no randomness, no thread-order-dependent
reductions (cKDTree answers each query independently; sums are numpy's).
"""

from __future__ import annotations

import math
import os

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["VoxelHashMap", "voxel_down_sample", "voxel_first_indices", "smallest_eigenvectors"]

_COORD_BITS = 18
_COORD_MASK = (1 << _COORD_BITS) - 1
_SUB_BITS = 9  # sub-cell index < 2**9, i.e. S <= 8

# normal states
_PENDING = 0
_VALID = 1
_NO_NORMAL = 2


def voxel_down_sample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per ``voxel_size`` voxel: the first one in input order.

    Keeps measured points (no voxel means, which float off the surface at
    edges and corners) and their input order, like KISS-ICP: ~2 ms for a
    120k-point HDL-64 scan, against ~4 ms for Open3D's voxel-mean
    ``voxel_down_sample``.  Deterministic.
    ``points``: finite (N,3) array.  Returns (M,3) float64.
    """
    pts = np.asarray(points)
    return pts[voxel_first_indices(pts, voxel_size)].astype(np.float64)


def voxel_first_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Ascending indices of the first point in each ``voxel_size`` voxel of finite (N,3) ``points``.

    Vectorised as a single ``np.sort`` of ``voxel key << index_bits | index``
    (numpy's SIMD sort), the voxel coordinates computed in the input's
    precision (float32 scans are not converted as a whole) and the key in
    float64 arithmetic (exact below 2**53).
    """
    pts = np.asarray(points)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    n = len(pts)
    if n == 0:
        return np.empty(0, dtype=np.int64)
    inv = 1.0 / float(voxel_size)
    # cells lie in [-half, half), with a margin for float32 rounding of p * inv
    half = math.floor(float(np.abs(pts).max()) * inv) + 2
    span = 2 * half
    idx_bits = max(1, (n - 1).bit_length())
    if span**3 >= 2 ** min(53, 63 - idx_bits):
        # absurdly spread input for this voxel size: lexicographic unique
        cells = np.floor(pts.astype(np.float64) * inv).astype(np.int64)
        _, keep = np.unique(cells, axis=0, return_index=True)
        return np.sort(keep)
    cells = np.floor(pts * pts.dtype.type(inv))
    cells += pts.dtype.type(half)
    key = cells[:, 0].astype(np.float64)
    key *= span
    key += cells[:, 1]
    key *= span
    key += cells[:, 2]
    packed = np.sort((key.astype(np.int64) << idx_bits) | np.arange(n, dtype=np.int64))
    vox = packed >> idx_bits
    first = np.empty(n, dtype=bool)
    first[0] = True
    np.not_equal(vox[1:], vox[:-1], out=first[1:])
    return np.sort(packed[first] & ((1 << idx_bits) - 1))


def smallest_eigenvectors(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form eigen analysis of a stack of symmetric 3x3 matrices.

    Returns ``(eigenvalues ascending (P,3), unit eigenvector of the smallest
    eigenvalue (P,3))``.  About 10x faster than ``np.linalg.eigh`` on a stack;
    accurate whenever the smallest eigenvalue is separated from the middle one
    (callers reject the rest as non-planar anyway).
    """
    a00, a01, a02 = cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2]
    a11, a12, a22 = cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    safe_p = np.where(p > 0.0, p, 1.0)
    # det(B)/2 with B = (A - qI)/p
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    r = np.clip(det / (2.0 * safe_p**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * math.pi / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min
    eig = np.stack([lam_min, lam_mid, lam_max], axis=1)

    # eigenvector of lam_min: the best-conditioned cross product of two rows of
    # (A - lam_min I)
    m = cov.copy()
    m[:, 0, 0] -= lam_min
    m[:, 1, 1] -= lam_min
    m[:, 2, 2] -= lam_min
    c01 = np.cross(m[:, 0], m[:, 1])
    c02 = np.cross(m[:, 0], m[:, 2])
    c12 = np.cross(m[:, 1], m[:, 2])
    cands = np.stack([c01, c02, c12], axis=1)  # (P,3,3)
    norms = np.einsum("pci,pci->pc", cands, cands)
    best = np.argmax(norms, axis=1)
    vec = cands[np.arange(len(cov)), best]
    nrm = np.sqrt(norms[np.arange(len(cov)), best])
    ok = nrm > 0.0
    vec[ok] /= nrm[ok, None]
    vec[~ok] = (0.0, 0.0, 1.0)
    return eig, vec


class VoxelHashMap:
    """Bounded world-frame point map with per-point normals (see module doc).

    ``update(world_points, origin)`` adds a scan and crops around the sensor;
    ``correspondences(query, max_distance)`` returns nearest map points with
    normals.  ``points`` / ``normals`` / ``has_normal`` expose the state
    (read-only).  ``num_threads`` is cKDTree's ``workers``: results do not
    depend on it; above 1 it was slower here (a thread start per query).
    """

    def __init__(
        self,
        voxel_size: float,
        max_distance: float,
        max_points_per_voxel: int,
        *,
        normal_neighbors: int = 10,
        normal_radius: float | None = None,
        min_normal_neighbors: int = 5,
        planarity: float = 3.0,
        normal_retries: int = 3,
        num_threads: int = 0,
    ) -> None:
        if voxel_size <= 0 or max_distance <= 0 or max_points_per_voxel < 1:
            raise ValueError("voxel_size, max_distance and max_points_per_voxel must be positive")
        self.voxel_size = float(voxel_size)
        self.max_distance = float(max_distance)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.sub_cells = int(min(8, max(1, round(math.sqrt(max_points_per_voxel)))))
        self.normal_neighbors = int(normal_neighbors)
        self.normal_radius = float(normal_radius if normal_radius is not None else voxel_size)
        self.min_normal_neighbors = int(min_normal_neighbors)
        self.planarity = float(planarity)
        self.normal_retries = int(normal_retries)
        self.workers = int(num_threads) if num_threads > 0 else (len(os.sched_getaffinity(0)) or 1)
        self.clear()

    # ------------------------------------------------------------------ state
    def clear(self) -> None:
        # Storage carries one padding row (index M: cKDTree's "no neighbour"
        # answer) that is never a valid match.
        self._keys = np.empty(0, dtype=np.int64)
        self._pts = np.zeros((1, 3), dtype=np.float64)
        self._nrm = np.zeros((1, 3), dtype=np.float64)
        self._state = np.full(1, _NO_NORMAL, dtype=np.int8)
        self._tries = np.zeros(1, dtype=np.int8)
        self._attempted = np.zeros(1, dtype=bool)
        self._tree: cKDTree | None = None

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def empty(self) -> bool:
        return len(self._keys) == 0

    @property
    def points(self) -> np.ndarray:
        """(M,3) world points (read-only view)."""
        v = self._pts[:-1]
        v.flags.writeable = False
        return v

    @property
    def normals(self) -> np.ndarray:
        """(M,3) unit normals; rows without a (yet) estimated normal are zero."""
        v = self._nrm[:-1]
        v.flags.writeable = False
        return v

    @property
    def has_normal(self) -> np.ndarray:
        """(M,) whether a point has a valid normal (estimated lazily)."""
        return self._state[:-1] == _VALID

    # ------------------------------------------------------------------- keys
    def _keys_of(self, points: np.ndarray) -> np.ndarray:
        scaled = points * (1.0 / self.voxel_size)
        coarse = np.floor(scaled)
        s = self.sub_cells
        sub = np.clip(((scaled - coarse) * s).astype(np.int64), 0, s - 1)
        c = coarse.astype(np.int64) & _COORD_MASK
        key = (c[:, 0] << (2 * _COORD_BITS)) | (c[:, 1] << _COORD_BITS) | c[:, 2]
        sub_idx = (sub[:, 0] * s + sub[:, 1]) * s + sub[:, 2]
        return (key << _SUB_BITS) | sub_idx

    # ----------------------------------------------------------------- update
    def update(self, points: np.ndarray, origin: np.ndarray) -> int:
        """Add world points and drop the map points farther than
        ``max_distance`` from ``origin`` (the sensor position).

        A new point is kept when its sub-cell is free (the map's point wins,
        then the first new one in input order) and its voxel still has room
        for it under ``max_points_per_voxel`` (the map's points count first,
        then the new ones in sub-cell order).  Returns how many were kept.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        m = len(self._keys)
        new_keys = self._keys_of(pts)
        order = np.argsort(new_keys, kind="stable")
        new_keys = new_keys[order]
        if len(new_keys):  # one point per sub-cell among the new ones
            first = np.empty(len(new_keys), dtype=bool)
            first[0] = True
            np.not_equal(new_keys[1:], new_keys[:-1], out=first[1:])
            order, new_keys = order[first], new_keys[first]
        n = len(new_keys)

        # merge the two sorted runs (stable: a map key precedes an equal new one)
        all_keys = np.concatenate([self._keys, new_keys])
        perm = np.argsort(all_keys, kind="stable")
        sk = all_keys[perm]
        is_new = perm >= m
        if n and m:
            dup = np.zeros(len(sk), dtype=bool)
            np.equal(sk[1:], sk[:-1], out=dup[1:])  # only a new key can repeat
            perm, sk, is_new = perm[~dup], sk[~dup], is_new[~dup]
        if n:
            # voxel cap: map points of the voxel + rank among its new points
            coarse = sk >> _SUB_BITS
            start = np.empty(len(coarse), dtype=bool)
            start[0] = True
            np.not_equal(coarse[1:], coarse[:-1], out=start[1:])
            gid = np.cumsum(start) - 1
            old = ~is_new
            map_count = np.add.reduceat(old.astype(np.int64), np.flatnonzero(start))
            new_before = np.cumsum(is_new) - is_new
            rank = new_before - new_before[start][gid]
            keep = old | (map_count[gid] + rank < self.max_points_per_voxel)
            perm, sk, is_new = perm[keep], sk[keep], is_new[keep]

        all_pts = np.concatenate([self._pts[:m], pts[order]]) if n else self._pts[:m]
        d = all_pts - origin
        near = (np.einsum("ij,ij->i", d, d) <= self.max_distance**2)[perm]
        perm, sk, is_new = perm[near], sk[near], is_new[near]
        inserted = int(np.count_nonzero(is_new))

        k = len(perm)
        old_idx = np.where(is_new, m, perm)  # new points read the padding row
        pts_out = np.empty((k + 1, 3))
        np.take(all_pts, perm, axis=0, out=pts_out[:k])
        pts_out[k] = 0.0
        nrm_out = np.empty((k + 1, 3))
        np.take(self._nrm, old_idx, axis=0, out=nrm_out[:k])
        nrm_out[k] = 0.0
        state = np.empty(k + 1, dtype=np.int8)
        np.take(self._state, old_idx, out=state[:k])
        state[:k][is_new] = _PENDING
        state[k] = _NO_NORMAL
        tries = np.empty(k + 1, dtype=np.int8)
        np.take(self._tries, old_idx, out=tries[:k])
        tries[:k][is_new] = 0
        tries[k] = 0
        self._keys, self._pts, self._nrm, self._state, self._tries = sk, pts_out, nrm_out, state, tries
        self._tree = None
        return inserted

    # ------------------------------------------------------------- searching
    def prepare(self) -> None:
        """Build this frame's KD-tree (once per map update)."""
        if self._tree is not None:
            return
        m = len(self._keys)
        self._attempted = np.zeros(m + 1, dtype=bool)
        # unbalanced, non-compact: ~2x faster to build, queries as fast
        self._tree = cKDTree(
            self._pts[:m] if m else self._pts,
            leafsize=16,
            balanced_tree=False,
            compact_nodes=False,
        )

    def _estimate_normals(self, idx: np.ndarray) -> None:
        """Normals of map points ``idx`` from their map neighbourhoods."""
        self._attempted[idx] = True
        m = len(self._keys)
        k = min(self.normal_neighbors, m)
        _, nb = self._tree.query(
            self._pts[idx], k=k, distance_upper_bound=self.normal_radius, workers=self.workers
        )
        nb = nb.reshape(len(idx), k)
        mask = nb < m
        cnt = mask.sum(axis=1)
        nbp = self._pts[nb]  # padding row is (0,0,0) and masked below
        w = mask.astype(np.float64)
        safe = np.maximum(cnt, 1).astype(np.float64)
        mean = (nbp * w[:, :, None]).sum(axis=1) / safe[:, None]
        cen = (nbp - mean[:, None, :]) * w[:, :, None]
        x, y, z = cen[..., 0], cen[..., 1], cen[..., 2]
        cov = np.empty((len(idx), 3, 3))
        cov[:, 0, 0] = (x * x).sum(axis=1)
        cov[:, 1, 1] = (y * y).sum(axis=1)
        cov[:, 2, 2] = (z * z).sum(axis=1)
        cov[:, 0, 1] = cov[:, 1, 0] = (x * y).sum(axis=1)
        cov[:, 0, 2] = cov[:, 2, 0] = (x * z).sum(axis=1)
        cov[:, 1, 2] = cov[:, 2, 1] = (y * z).sum(axis=1)
        eig, vec = smallest_eigenvectors(cov)
        planar = (cnt >= self.min_normal_neighbors) & (eig[:, 1] > self.planarity * eig[:, 0])
        good = idx[planar]
        self._nrm[good] = vec[planar]
        self._state[good] = _VALID
        failed = idx[~planar]
        self._tries[failed] += 1
        self._state[failed[self._tries[failed] > self.normal_retries]] = _NO_NORMAL

    def correspondences(
        self, query: np.ndarray, max_distance: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest map point of each query point within ``max_distance``.

        Returns ``(query_indices, map_points, map_normals)`` for the queries
        whose nearest map point lies within range and has a normal.  Normals
        are estimated here, lazily, for matched points still pending (at
        most one attempt per point per map update).
        """
        self.prepare()
        if len(self._keys) == 0:
            return np.empty(0, dtype=np.intp), np.empty((0, 3)), np.empty((0, 3))
        _, nn = self._tree.query(
            query, k=1, distance_upper_bound=max_distance, workers=self.workers
        )
        state = self._state[nn]
        todo = (state == _PENDING) & ~self._attempted[nn]
        if todo.any():
            self._estimate_normals(np.unique(nn[todo]))
            state = self._state[nn]
        sel = np.flatnonzero(state == _VALID)
        nn = nn[sel]
        return sel, self._pts[nn], self._nrm[nn]
