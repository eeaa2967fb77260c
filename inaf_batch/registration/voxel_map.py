"""World-frame local map for scan-to-map ICP: a bounded voxel hash with normals.

The map is a set of world points addressed by a **63-bit voxel key**, so every
operation is a vectorised numpy pass (sort / searchsorted / mask / take)
instead of a per-point hash-table walk:

* key = coarse voxel (``voxel_size``, 3 x 18 bits, wrapping) followed by a
  sub-cell index inside that voxel (``S x S x S`` sub-cells with
  ``S = round(sqrt(max_points_per_voxel))``).  A sub-cell holds at most one
  point, a voxel at most ``max_points_per_voxel`` points, the first ones to
  arrive win (KISS-ICP's "minimum spacing inside a voxel" rule, quantised).
* Two parts, so that a frame neither rewrites the map nor rebuilds a tree over
  all of it: a **base**, sorted by key with its ``scipy.spatial.cKDTree``, and
  the **recent** points appended since, with a small tree rebuilt on every
  update.  A query asks both trees and keeps the nearer answer.  Once the
  recent part holds ``rebuild_fraction`` of the base, the two are merged into
  a new base (on simulated KITTI about every 10 frames).  Before, the whole
  map was merge-sorted and its tree rebuilt every frame: 32 of the 51 ms a
  scan took; now 7 of 30.
* Points farther than ``max_distance`` from the current sensor position are
  dropped on every update (marked removed, never matched nor used for a
  normal, and left out at the next merge), so the map stays bounded.
* Normals are estimated **lazily, once per point**: the first time a search
  returns a point whose normal is pending, its ``normal_neighbors`` nearest
  map points within ``normal_radius`` give a covariance whose smallest
  eigenvector is the normal (closed-form 3x3 eigen-solver, vectorised).  Only
  the ~1.5k points per KITTI frame that actually get matched pay for it.  A
  point whose neighbourhood is not planar (line-like, e.g. a lone ring
  segment on far ground that later scans will complete, or scattered) stays
  pending and is retried after later updates, ``normal_retries`` times at
  most, then is marked as having no normal and never matched.
* One alignment searches the same points several times, each a little moved.  A
  ``NearestMemo`` keeps each point's three nearest map points and the distance of
  the fourth: while the nearest of those three is nearer than the fourth less
  the distance moved, it is the nearest of all, so later searches ask the trees
  only for the rest (one in twenty on simulated KITTI) and give the same answers.

Everything here is deterministic: no randomness, no thread-order-dependent
reductions (cKDTree answers each query independently; sums are numpy's).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["NearestMemo", "VoxelHashMap", "voxel_down_sample", "voxel_first_indices", "smallest_eigenvectors"]

_COORD_BITS = 18
_COORD_MASK = (1 << _COORD_BITS) - 1
_SUB_BITS = 9  # sub-cell index < 2**9, i.e. S <= 8

# normal states
_PENDING = 0
_VALID = 1
_NO_NORMAL = 2
_REMOVED = 3  # cropped away; left in place until the next rebuild

# Distances this close to a decision's boundary are searched again rather than reused: far above
# the rounding of a float64 distance between points a few km apart, far below any map spacing.
_MEMO_MARGIN = 1e-9
# Map points a NearestMemo asks the trees for: the nearest few and, from the last, a clearance.
# On simulated KITTI 2 decides 73 % of the later searches, 3 90 %, 4 95 %, at about the same cost.
MEMO_NEIGHBOURS = 4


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

    Vectorised as one ``np.sort`` of ``voxel key << index_bits | index``
    (numpy's SIMD sort), the voxel coordinates computed in the input's
    precision (float32 scans are not converted as a whole) and the key in
    float64 arithmetic (exact below 2**53).  Only the points whose voxel
    differs from the previous point's are sorted: the others cannot be first
    in theirs, and in a scan's own order most neighbours share a voxel (two
    thirds at 0.35 m, five sixths at 1 m on simulated HDL-64 scans), so the
    sort is several times shorter.
    """
    pts = np.asarray(points)
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    n = len(pts)
    if n == 0:
        return np.empty(0, dtype=np.int64)
    cells = pts * pts.dtype.type(1.0 / float(voxel_size))
    np.floor(cells, out=cells)  # in place: a fresh multi-MB temporary costs more than the floor
    idx_bits = max(1, (n - 1).bit_length())
    key = _cell_keys(cells, 2 ** min(53, 63 - idx_bits))
    if key is None:  # absurdly spread for this voxel size: lexicographic unique of the same cells
        _, keep = np.unique(cells, axis=0, return_index=True)
        return np.sort(keep)
    candidates = np.flatnonzero(_starts_of_runs(key))
    packed = np.sort((key[candidates] << idx_bits) | candidates)
    first = _starts_of_runs(packed >> idx_bits)
    return np.sort(packed[first] & ((1 << idx_bits) - 1))


def _cell_keys(cells: np.ndarray, limit: int) -> np.ndarray | None:
    """One int64 key below ``limit`` per (N,3) whole-numbered cell (shifted in place where a key
    is returned), equal keys for equal cells; None where the cells spread too far for that.  The
    cells are counted from minus their largest magnitude (one fast pass), or, for points far
    from the origin (a stretch of a long drive in world coordinates), from their own lowest cell
    on each axis."""
    half = int(np.abs(cells).max())
    if (2 * half + 1) ** 3 < limit:
        cells += cells.dtype.type(half)
        span = (2 * half + 1,) * 3
    else:
        low, high = cells.min(axis=0), cells.max(axis=0)
        span = tuple(int(h) - int(lo) + 1 for lo, h in zip(low, high))
        if span[0] * span[1] * span[2] >= limit:
            return None
        cells -= low  # whole numbers close together, so exact
    key = cells[:, 0].astype(np.float64)
    key *= span[1]
    key += cells[:, 1]
    key *= span[2]
    key += cells[:, 2]
    return key.astype(np.int64)


def _starts_of_runs(values: np.ndarray) -> np.ndarray:
    """Whether each element differs from the one before it (the first always does)."""
    starts = np.empty(len(values), dtype=bool)
    starts[:1] = True
    np.not_equal(values[1:], values[:-1], out=starts[1:])
    return starts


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


@dataclass
class NearestMemo:
    """What one alignment's searches learnt about the nearest map points of its query points, so
    that the next search of the same points asks the trees only for those that may have changed.

    At the last search of point i from ``at[i]``, its ``MEMO_NEIGHBOURS - 1`` nearest alive map
    points within ``radius`` were ``rows[i]`` (0: none), and every other alive map point lay at
    least ``clear[i]`` away.  By the triangle inequality, once the point has moved by ``d``, any
    other map point lies at least ``clear[i] - d`` away: while the nearest of the remembered
    points is nearer than that, it is the nearest of all.  Valid for one state of one map
    (``version``); start a new memo for each alignment."""

    version: int = -1
    radius: float = math.nan
    at: np.ndarray | None = None
    rows: np.ndarray | None = None
    clear: np.ndarray | None = None

    def fits(self, version: int, radius: float, count: int) -> bool:
        return self.at is not None and self.version == version and self.radius == radius and len(self.at) == count


class VoxelHashMap:
    """Bounded world-frame point map with per-point normals (see module doc).

    ``update(world_points, origin)`` adds a scan and crops around the sensor;
    ``correspondences(query, max_distance)`` returns nearest map points with
    normals.  ``points`` / ``normals`` / ``has_normal`` expose the state
    (read-only).  ``num_threads`` is cKDTree's ``workers``: results do not
    depend on it; above 1 it was slower here (a thread start per query).
    ``rebuild_fraction``: the recent part is merged into the base (and the
    base's tree rebuilt) once it holds this share of the base's points.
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
        rebuild_fraction: float = 0.15,
    ) -> None:
        if voxel_size <= 0 or max_distance <= 0 or max_points_per_voxel < 1:
            raise ValueError("voxel_size, max_distance and max_points_per_voxel must be positive")
        if not rebuild_fraction > 0:
            raise ValueError("rebuild_fraction must be positive")
        self.voxel_size = float(voxel_size)
        self.max_distance = float(max_distance)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.sub_cells = int(min(8, max(1, round(math.sqrt(max_points_per_voxel)))))
        self.normal_neighbors = int(normal_neighbors)
        self.normal_radius = float(normal_radius if normal_radius is not None else voxel_size)
        self.min_normal_neighbors = int(min_normal_neighbors)
        self.planarity = float(planarity)
        self.normal_retries = int(normal_retries)
        self.rebuild_fraction = float(rebuild_fraction)
        self.workers = int(num_threads) if num_threads > 0 else (len(os.sched_getaffinity(0)) or 1)
        self.clear()

    # ------------------------------------------------------------------ state
    def clear(self) -> None:
        # Storage row 0 is padding (the answer for "no neighbour"), never a valid match; rows
        # 1..n_base are the base, sorted by key; rows n_base+1..n the recent points, in arrival order.
        self._n = 0
        self._n_base = 0
        self._removed = 0
        self._pts = np.zeros((1, 3), dtype=np.float64)
        self._nrm = np.zeros((1, 3), dtype=np.float64)
        self._state = np.full(1, _NO_NORMAL, dtype=np.int8)
        self._tries = np.zeros(1, dtype=np.int8)
        self._attempted = np.zeros(1, dtype=bool)
        self._base_keys = np.empty(0, dtype=np.int64)
        self._recent_keys = np.empty(0, dtype=np.int64)  # sorted
        self._recent_rows = np.empty(0, dtype=np.int64)  # the storage row of each
        self._base_tree: cKDTree | None = None
        self._recent_tree: cKDTree | None = None
        self._trees_ready = False
        # what a NearestMemo was learnt on; counts on across clear(), so no old memo fits again
        self._version = self.__dict__.get("_version", 0) + 1

    def __len__(self) -> int:
        return self._n - self._removed

    @property
    def empty(self) -> bool:
        return len(self) == 0

    def _alive_rows(self) -> np.ndarray:
        return 1 + np.flatnonzero(self._state[1 : self._n + 1] != _REMOVED)

    def _view(self, array: np.ndarray) -> np.ndarray:
        v = array[self._alive_rows()]
        v.flags.writeable = False
        return v

    @property
    def points(self) -> np.ndarray:
        """(M,3) world points (read-only copy)."""
        return self._view(self._pts)

    @property
    def normals(self) -> np.ndarray:
        """(M,3) unit normals; rows without a (yet) estimated normal are zero."""
        return self._view(self._nrm)

    @property
    def has_normal(self) -> np.ndarray:
        """(M,) whether a point has a valid normal (estimated lazily)."""
        return self._state[self._alive_rows()] == _VALID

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

    def _reserve(self, rows: int) -> None:
        """Room for ``rows`` storage rows (padding included), growing geometrically."""
        capacity = len(self._pts)
        if rows <= capacity:
            return
        capacity = max(rows, 2 * capacity)
        for name in ("_pts", "_nrm", "_state", "_tries"):
            old = getattr(self, name)
            grown = np.zeros((capacity,) + old.shape[1:], dtype=old.dtype)
            grown[: self._n + 1] = old[: self._n + 1]
            setattr(self, name, grown)
        self._attempted = np.zeros(capacity, dtype=bool)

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
        order, new_keys = self._admitted(pts)
        new_pts = pts[order]
        d = new_pts - origin
        near = np.einsum("ij,ij->i", d, d) <= self.max_distance**2
        new_pts, new_keys = new_pts[near], new_keys[near]
        self._crop(origin)
        self._append(new_pts, new_keys)
        if self._n - self._n_base > self.rebuild_fraction * self._n_base or self._removed > self.rebuild_fraction * self._n:
            self._rebuild()
        self._trees_ready = False
        self._version += 1
        return len(new_pts)

    def _admitted(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(indices into ``pts``, their keys, ascending) of the new points the map takes."""
        keys = self._keys_of(pts)
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        if len(keys) == 0:
            return order, keys
        first = _starts_of_runs(keys)  # one point per sub-cell among the new ones
        free = first & ~_contains(self._base_keys, keys) & ~_contains(self._recent_keys, keys)
        order, keys = order[free], keys[free]
        if len(keys) == 0:
            return order, keys
        # voxel cap: the map's points of the voxel, then the new ones in sub-cell order
        coarse = keys >> _SUB_BITS
        start = _starts_of_runs(coarse)
        group_start = np.flatnonzero(start)
        rank = np.arange(len(keys)) - group_start[np.cumsum(start) - 1]
        in_map = _voxel_counts(self._base_keys, coarse) + _voxel_counts(self._recent_keys, coarse)
        keep = in_map + rank < self.max_points_per_voxel
        return order[keep], keys[keep]

    def _crop(self, origin: np.ndarray) -> None:
        """Mark the stored points farther than ``max_distance`` from ``origin`` removed."""
        if self._n == 0:
            return
        d = self._pts[1 : self._n + 1] - origin
        far = np.einsum("ij,ij->i", d, d) > self.max_distance**2
        state = self._state[1 : self._n + 1]
        far &= state != _REMOVED
        count = int(np.count_nonzero(far))
        if count:
            state[far] = _REMOVED
            self._removed += count

    def _append(self, pts: np.ndarray, keys: np.ndarray) -> None:
        k = len(pts)
        if k == 0:
            return
        self._reserve(self._n + k + 1)
        rows = np.arange(self._n + 1, self._n + k + 1)
        self._pts[rows] = pts
        self._nrm[rows] = 0.0
        self._state[rows] = _PENDING
        self._tries[rows] = 0
        self._n += k
        merged = np.concatenate([self._recent_keys, keys])
        by_key = np.argsort(merged, kind="stable")
        self._recent_keys = merged[by_key]
        self._recent_rows = np.concatenate([self._recent_rows, rows])[by_key]

    def _rebuild(self) -> None:
        """Merge the recent points into the base, sorted by key, and drop the removed ones."""
        keys = np.concatenate([self._base_keys, self._recent_keys])
        rows = np.concatenate([np.arange(1, self._n_base + 1), self._recent_rows])
        by_key = np.argsort(keys, kind="stable")
        keys, rows = keys[by_key], rows[by_key]
        alive = self._state[rows] != _REMOVED
        keys, rows = keys[alive], rows[alive]
        n = len(rows)
        take = np.concatenate([[0], rows])
        self._pts = self._pts[take]
        self._nrm = self._nrm[take]
        self._state = self._state[take]
        self._tries = self._tries[take]
        self._attempted = np.zeros(n + 1, dtype=bool)
        self._n = self._n_base = n
        self._removed = 0
        self._base_keys = keys
        self._recent_keys = np.empty(0, dtype=np.int64)
        self._recent_rows = np.empty(0, dtype=np.int64)
        self._base_tree = None

    # ------------------------------------------------------------- searching
    def prepare(self) -> None:
        """Build the trees this map update needs: the recent part's (every update, small) and the
        base's (after a rebuild only)."""
        if self._trees_ready:
            return
        self._attempted[:] = False
        if self._base_tree is None and self._n_base:
            self._base_tree = _tree(self._pts[1 : self._n_base + 1])
        recent = self._n - self._n_base
        self._recent_tree = _tree(self._pts[self._n_base + 1 : self._n + 1]) if recent else None
        self._trees_ready = True

    def _parts(self) -> list[tuple[cKDTree, int]]:
        """(tree, storage row of its point 0) of each part that holds points."""
        parts = []
        if self._n_base and self._base_tree is not None:
            parts.append((self._base_tree, 1))
        if self._recent_tree is not None:
            parts.append((self._recent_tree, self._n_base + 1))
        return parts

    def _query(self, points: np.ndarray, k: int, radius: float) -> np.ndarray:
        """(P, <=k) storage rows of each point's ``k`` nearest stored points within ``radius``,
        nearest first, 0 past the last; removed points included.  A tie goes to the base."""
        dists, rows = [], []
        for tree, first_row in self._parts():
            kk = min(k, tree.n)
            dist, idx = tree.query(points, k=kk, distance_upper_bound=radius, workers=self.workers)
            dists.append(dist.reshape(len(points), kk))
            rows.append(np.where(idx < tree.n, idx + first_row, 0).reshape(len(points), kk))
        if len(rows) == 1:
            return rows[0]
        dist, row = np.hstack(dists), np.hstack(rows)
        if k == 1:
            return np.take_along_axis(row, np.argmin(dist, axis=1)[:, None], axis=1)
        return np.take_along_axis(row, np.argsort(dist, axis=1, kind="stable")[:, :k], axis=1)

    def _nearest_alive(self, points: np.ndarray, k: int, radius: float) -> np.ndarray:
        """(P,k) storage rows of each point's ``k`` nearest points within ``radius`` that are not
        removed, nearest first, 0 past the last: the answer of a map without them.  Where removed
        points took some of the ``k`` places, those queries are asked again for more."""
        k = min(k, len(self))
        out = np.zeros((len(points), k), dtype=np.int64)
        if k == 0 or not self._parts():
            return out
        rows = self._query(points, k, radius)
        if not self._removed:
            return rows
        todo, asked = np.arange(len(points)), k
        while True:
            alive = (rows != 0) & (self._state[rows] != _REMOVED)
            front = np.argsort(~alive, axis=1, kind="stable")[:, :k]
            out[todo] = np.take_along_axis(np.where(alive, rows, 0), front, axis=1)
            # short of k and every place filled: more may lie beyond
            more = (alive.sum(axis=1) < k) & (rows != 0).all(axis=1)
            if not more.any() or asked >= self._n:
                return out
            todo, asked = todo[more], min(2 * asked, self._n)
            rows = self._query(points[todo], asked, radius)

    def _estimate_normals(self, idx: np.ndarray) -> None:
        """Normals of the stored points at rows ``idx`` from their map neighbourhoods."""
        self._attempted[idx] = True
        nb = self._nearest_alive(self._pts[idx], self.normal_neighbors, self.normal_radius)
        mask = nb > 0
        cnt = mask.sum(axis=1)
        nbp = self._pts[nb]  # the padding row is (0,0,0) and masked below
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

    def _nearest_remembered(self, query: np.ndarray, radius: float, memo: NearestMemo) -> np.ndarray:
        """(P,) storage row of each query point's nearest alive point within ``radius``, 0 for
        none: the answer of ``_nearest_alive(query, 1, radius)``, from ``memo`` where it decides it,
        from the trees (a few nearest, to learn the clearance) where it does not."""
        if not memo.fits(self._version, radius, len(query)):
            memo.version, memo.radius = self._version, radius
            memo.at, memo.rows, memo.clear = query.copy(), *self._nearest_with_clearance(query, radius)
            return memo.rows[:, 0].copy()
        step = query - memo.at
        moved = np.sqrt(np.einsum("ij,ij->i", step, step))
        offset = query[:, None, :] - self._pts[memo.rows]
        dist = np.sqrt(np.einsum("pki,pki->pk", offset, offset))
        dist[memo.rows == 0] = np.inf
        order = np.argsort(dist, axis=1, kind="stable")
        best = np.take_along_axis(dist, order[:, :1], axis=1)[:, 0]
        second = np.take_along_axis(dist, order[:, 1:2], axis=1)[:, 0] if dist.shape[1] > 1 else np.full(len(query), np.inf)
        # decided where the nearest remembered point is clearly the nearest of all, and clearly
        # inside or outside the radius (a point that had none within it may have one now)
        kept = (best < memo.clear - moved - _MEMO_MARGIN) & (second > best + _MEMO_MARGIN) & (np.abs(best - radius) > _MEMO_MARGIN)
        nearest = np.take_along_axis(memo.rows, order[:, :1], axis=1)[:, 0]
        nn = np.where(kept & (best < radius), nearest, 0)
        todo = np.flatnonzero(~kept)
        if len(todo):
            memo.at[todo] = query[todo]
            memo.rows[todo], memo.clear[todo] = self._nearest_with_clearance(query[todo], radius)
            nn[todo] = memo.rows[todo, 0]
        return nn

    def _nearest_with_clearance(self, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(rows, clearance) of each point: its ``MEMO_NEIGHBOURS - 1`` nearest alive points
        within ``radius`` (0: none) and the distance of the next (``radius`` where there is none
        within it): no other alive point is nearer than that.  A map of fewer points gives all of
        those within ``radius``, and ``radius``."""
        rows = self._nearest_alive(points, MEMO_NEIGHBOURS, radius)
        clear = np.full(len(points), radius)
        if rows.shape[1] < MEMO_NEIGHBOURS:
            return rows, clear
        last = rows[:, -1]
        far = last > 0
        offset = points[far] - self._pts[last[far]]
        clear[far] = np.sqrt(np.einsum("ij,ij->i", offset, offset))
        return rows[:, :-1].copy(), clear

    def correspondences(
        self, query: np.ndarray, max_distance: float, memo: NearestMemo | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest map point of each query point within ``max_distance``.

        Returns ``(query_indices, map_points, map_normals)`` for the queries
        whose nearest map point lies within range and has a normal.  Normals
        are estimated here, lazily, for matched points still pending (at
        most one attempt per point per map update).  With a ``memo`` (the same
        query points, moved, searched again), the same answer asks the trees
        only for the points the memo cannot decide.
        """
        self.prepare()
        if self.empty:
            return np.empty(0, dtype=np.intp), np.empty((0, 3)), np.empty((0, 3))
        if memo is None:
            nn = self._nearest_alive(query, 1, max_distance)[:, 0]
        else:
            nn = self._nearest_remembered(query, max_distance, memo)
        state = self._state[nn]
        todo = (state == _PENDING) & ~self._attempted[nn]
        if todo.any():
            self._estimate_normals(np.unique(nn[todo]))
            state = self._state[nn]
        sel = np.flatnonzero(state == _VALID)
        nn = nn[sel]
        return sel, self._pts[nn], self._nrm[nn]


def _tree(points: np.ndarray) -> cKDTree:
    # unbalanced, non-compact: ~2x faster to build, queries as fast
    return cKDTree(points, leafsize=16, balanced_tree=False, compact_nodes=False)


def _contains(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Whether each of ``keys`` is in ``sorted_keys``."""
    if len(sorted_keys) == 0:
        return np.zeros(len(keys), dtype=bool)
    at = np.searchsorted(sorted_keys, keys)
    return sorted_keys[np.minimum(at, len(sorted_keys) - 1)] == keys


def _voxel_counts(sorted_keys: np.ndarray, coarse: np.ndarray) -> np.ndarray:
    """How many of ``sorted_keys`` lie in each voxel ``coarse`` (a key without its sub-cell)."""
    if len(sorted_keys) == 0:
        return np.zeros(len(coarse), dtype=np.int64)
    low = np.searchsorted(sorted_keys, coarse << _SUB_BITS)
    high = np.searchsorted(sorted_keys, (coarse + 1) << _SUB_BITS)
    return high - low
