"""Procedural worlds laid along a trajectory, ray-cast with Open3D (Embree).

:meth:`Scene.along` builds, once per drive, a static world of triangle meshes around the
trajectory and a set of moving vehicles with paths of their own; :meth:`Scene.cast` intersects
rays with both at given times (:mod:`inaf_batch.sim.ray_cast`). The scene kinds, labels and
materials are in :mod:`inaf_batch.sim.layout`.

Layout
------
The road follows the trajectory: its *centreline frame* is the LiDAR pose resampled every metre
of arc length, lowered by ``mount_height`` along the (lightly smoothed) pose z axis, with the
heading from the path and the cross slope from the pose, and straight, level-headed extensions
of ``extension`` m beyond both ends. The ego vehicle drives in the rightmost lane (right-hand
traffic); the lateral coordinate ``u`` is positive to the left. The cross-section per kind
(lanes, parking, median, kerb, sidewalk) is in :data:`inaf_batch.sim.layout.LAYOUTS`.

* ``urban``: a two-lane street with parking lanes, dashed centre line, kerbs (0.13 m) and 3 m
  sidewalks; blocks of buildings (8-24 m tall) with varied set-back, facade protrusions, gaps,
  walls in some gaps, side streets; a second row of taller buildings behind; street trees on
  some stretches; street lamps and signs; parked cars on both sides; traffic both ways.
* ``suburban``: a narrower street, sidewalk plus grass verge, detached houses with gable roofs
  set back 3-9 m, fences and hedges, many trees in yards, fewer parked cars and less traffic.
* ``corridor``: a long tunnel (walls, walkways and an arched ceiling) with nothing along it but
  ceiling lamps and rare wall signs - the ICP-starving case (degenerate along the axis).
* ``highway``: 3+3 lanes, shoulders, a jersey barrier in the median, guard rails, open terrain
  with embankments, sparse tree clusters, signs, gantries and lamp posts, fast traffic.

The ground beyond the sidewalks is a 2 m heightfield within ``terrain_radius`` of the path.
Objects are only placed where their footprint keeps clear of every pass's road (a 0.5 m
raster of the road bands of the whole centreline), so loops, revisits and crossings (kitti:00)
stay consistent; an object overlapping one placed earlier along the path is dropped.

Materials: every triangle has a reflectivity (albedo 0..1), a semantic label (:class:`Label`)
and a material (``OPAQUE``, ``GLASS`` for car cabins, ``FACADE`` for building walls); the
geometry ids of the ray-casting scene are one mesh per label, and ``(geometry id, primitive id)``
index the per-triangle tables. At cast time fixed world-space textures modulate the albedo of the
ground (+-25 %) and of facades, and a regular grid of windows (1.6 x 1.65 m every 3.2 x 3.1 m)
turns facade hits into ``GLASS``, which the sensor mostly loses or ranges behind the pane.

Moving vehicles are analytic oriented boxes (body and cabin) driving along the road's lanes at
constant speed, both directions, wrapping around at the ends of the centreline; a vehicle whose
box would overlap the ego car at the time of a cast is hidden (this only happens where the path
revisits a road in the other direction). Their pose is evaluated at each ray's own time.
"""

from __future__ import annotations

import math
import time as _time
import zlib

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from . import meshes
from .layout import FACADE, GLASS, LABELS, OPAQUE, Label, SceneConfig
from .ray_cast import RayCasting
from .trajectory import Trajectory

__all__ = ["Scene"]

# ------------------------------------------------------------------------------ helpers
def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _gauss_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 (edge-padded), sigma in samples."""
    if sigma <= 0 or len(x) < 3:
        return x.copy()
    r = int(3 * sigma)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)], 0)
    out = np.empty_like(x)
    for c in range(x.shape[1]):
        out[:, c] = np.convolve(pad[:, c], k, mode="valid")
    return out


class _CellSet:
    """A set of 2D raster cells (sorted int64 keys) with vectorised membership."""

    def __init__(self, xy: np.ndarray, cell: float) -> None:
        self.cell = cell
        self.keys = np.sort(self._keys(xy))  # duplicates are harmless for membership

    def _keys(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor(np.asarray(xy)[:, :2] / self.cell).astype(np.int64)
        return (ij[:, 0] << 32) + (ij[:, 1] + (1 << 31))

    def contains(self, xy: np.ndarray) -> np.ndarray:
        if len(self.keys) == 0 or len(xy) == 0:
            return np.zeros(len(xy), dtype=bool)
        k = self._keys(xy)
        i = np.clip(np.searchsorted(self.keys, k), 0, len(self.keys) - 1)
        return self.keys[i] == k


def _smooth_noise(rng: np.random.Generator, n: int = 3, wavelengths=(20.0, 80.0)):
    """A deterministic smooth 2D field in [-1, 1] (sum of random plane waves)."""
    lam = rng.uniform(wavelengths[0], wavelengths[1], n)
    ang = rng.uniform(0, np.pi, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    k = (2 * np.pi / lam)[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)

    def f(xy: np.ndarray) -> np.ndarray:
        return np.sin(xy[:, :2] @ k.T + ph).mean(axis=1)

    return f


class _Centreline:
    """The road frame along arc length ``s``: position (ego-lane centre on the road), unit
    tangent, lateral (left) and up vectors, sampled every ``ds``; local coordinates."""

    def __init__(self, s, pos, tan, lat, up) -> None:
        self.s, self.pos, self.tan, self.lat, self.up = s, pos, tan, lat, up
        self.tree = cKDTree(pos[:, :2])

    @classmethod
    def from_trajectory(cls, traj: Trajectory, origin: np.ndarray, height: float, extension: float, ds: float = 1.0) -> "_Centreline":
        t0, t1 = traj.stamps[0], traj.stamps[-1]
        if len(traj) > 1:
            step = min(0.02, float(np.min(np.diff(traj.stamps))) / 2.0)
            times = np.append(np.arange(t0, t1, step), t1)
            P = traj.interpolate(times)
            seg = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
            s_t = np.concatenate([[0.0], np.cumsum(seg)])
            total = float(s_t[-1])
        else:
            total = 0.0
        if total > 2.0 * ds:
            keep = np.concatenate([[True], np.diff(s_t) > 1e-9])
            n = int(math.floor(total / ds))
            s_main = np.append(ds * np.arange(n + 1), total) if total - n * ds > 0.25 * ds else ds * np.arange(n + 1)
            tg = np.interp(s_main, s_t[keep], times[keep])
            Pg = traj.interpolate(tg)
        else:  # (almost) standing still: only the pose at the first stamp
            s_main = np.zeros(1)
            Pg = traj.poses[:1].copy()
        up = _normalize(_gauss_smooth(Pg[:, :3, 2], sigma=3.0 / ds))
        pos = Pg[:, :3, 3] - origin - height * up
        if len(pos) > 2:
            tan = _normalize(np.gradient(pos, s_main, axis=0))
        else:
            tan = _normalize(Pg[:, :3, 0].copy())
        # straight extensions, heading of the end poses, level
        f0 = _normalize(np.array([tan[0, 0], tan[0, 1], 0.0]))
        f1 = _normalize(np.array([tan[-1, 0], tan[-1, 1], 0.0]))
        ne = max(int(round(extension / ds)), 1)
        d = ds * np.arange(1, ne + 1)
        # An extension stops where it would run into another part of the path (a loop closing
        # on its start, a road driven later): that road is laid by the path itself.
        tree = cKDTree(pos[:, :2])
        clearance = 25.0

        def clip(ext: np.ndarray, from_start: bool) -> int:
            near = tree.query_ball_point(ext[:, :2], clearance)
            for k, nb in enumerate(near):
                if nb:
                    far = s_main[nb] > d[k] + 2 * clearance if from_start else s_main[nb] < s_main[-1] - d[k] - 2 * clearance
                    if np.any(far):
                        return k
            return len(ext)

        back = pos[0] - d[:, None] * f0
        fwd = pos[-1] + d[:, None] * f1
        nb_, nf_ = clip(back, True), clip(fwd, False)
        back, fwd = back[:nb_][::-1], fwd[:nf_]
        pos = np.concatenate([back, pos, fwd])
        tan = np.concatenate([np.repeat(f0[None], nb_, 0), tan, np.repeat(f1[None], nf_, 0)])
        up = np.concatenate([np.repeat(up[:1], nb_, 0), up, np.repeat(up[-1:], nf_, 0)])
        s = np.concatenate([-d[:nb_][::-1], s_main, s_main[-1] + d[:nf_]])
        lat = _normalize(np.cross(up, tan))
        up = _normalize(np.cross(tan, lat))
        return cls(s, pos, tan, lat, up)

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=np.float64)
        out = []
        for arr in (self.pos, self.tan, self.lat, self.up):
            out.append(np.stack([np.interp(s, self.s, arr[:, c]) for c in range(3)], -1))
        pos, tan, lat, up = out
        return pos, _normalize(tan), _normalize(lat), _normalize(up)

    def point(self, s: np.ndarray, u: np.ndarray, z: np.ndarray | float = 0.0) -> np.ndarray:
        pos, _, lat, up = self.frame(s)
        return pos + np.asarray(u)[..., None] * lat + np.asarray(z)[..., None] * up

    def yaw(self, s: np.ndarray) -> np.ndarray:
        _, tan, _, _ = self.frame(s)
        return np.arctan2(tan[:, 1], tan[:, 0])

    def band(self, u_lo: float, u_hi: float, sub: int = 5, du: float = 0.2) -> np.ndarray:
        """Points covering the band ``u_lo <= u <= u_hi`` densely (for rasterising masks)."""
        f = np.arange(sub) / sub
        s = (self.s[:-1, None] + f[None, :] * np.diff(self.s)[:, None]).reshape(-1)
        s = np.append(s, self.s[-1])
        pos, _, lat, _ = self.frame(s)
        u = np.arange(u_lo, u_hi + 0.5 * du, du)
        return (pos[:, None, :2] + u[None, :, None] * lat[:, None, :2]).reshape(-1, 2)


class _Builder:
    """Collects triangles per label with per-triangle reflectivity and material."""

    def __init__(self) -> None:
        self.parts: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = {}

    def add(self, label: Label, v: np.ndarray, f: np.ndarray, refl: np.ndarray | float, material: np.ndarray | int = 0) -> None:
        if len(f) == 0:
            return
        refl = np.broadcast_to(np.asarray(refl, dtype=np.float32), (len(f),))
        mat = np.broadcast_to(np.asarray(material, dtype=np.uint8), (len(f),))
        self.parts.setdefault(int(label), []).append((v, f, np.ascontiguousarray(refl), np.ascontiguousarray(mat)))

    def add_owned(self, label: Label, mesh: tuple[np.ndarray, np.ndarray, np.ndarray], refl_per_owner: np.ndarray, material_per_owner: np.ndarray | int = 0) -> None:
        v, f, owner = mesh
        mat = np.broadcast_to(np.asarray(material_per_owner, dtype=np.uint8), (int(owner.max()) + 1 if len(owner) else 0,))
        self.add(label, v, f, np.asarray(refl_per_owner, dtype=np.float32)[owner], mat[owner] if len(owner) else 0)


# ------------------------------------------------------------------------------ Scene
class Scene(RayCasting):
    """A static ray-casting world plus moving vehicles, built along one trajectory."""

    def __init__(self) -> None:  # use Scene.along
        raise TypeError("build a Scene with Scene.along(trajectory, config)")

    # ---------------------------------------------------------------- construction
    @classmethod
    def along(cls, trajectory: Trajectory, config: SceneConfig = SceneConfig()) -> "Scene":
        self = object.__new__(cls)
        t_start = _time.perf_counter()
        self.config = config
        self.layout = config.layout
        self.trajectory = trajectory
        self._rng = np.random.default_rng([int(config.seed) & 0xFFFFFFFF, zlib.crc32(config.kind.encode()), 7])
        # local origin for float32 ray casting
        self.origin = np.round(trajectory.positions.mean(axis=0), 0)
        self.cl = _Centreline.from_trajectory(trajectory, self.origin, config.mount_height, config.extension)
        self._builder = _Builder()
        self._build_masks()
        self._build_road()
        kind = config.kind
        if kind == "urban":
            self._build_urban()
        elif kind == "suburban":
            self._build_suburban()
        elif kind == "corridor":
            self._build_corridor()
        else:
            self._build_highway()
        self._build_terrain()
        self._build_vehicles()
        self._finish()
        del self._builder
        self.build_seconds = _time.perf_counter() - t_start
        return self

    # masks -------------------------------------------------------------------
    def _build_masks(self) -> None:
        # 0.25 m rasters of the road bands of the whole centreline (every pass). A query point
        # up to ~0.35 m outside a band can read as inside, so footprints are tested shrunk by
        # _SHRINK (see _clear_of).
        L, cl = self.layout, self.cl
        cell = 0.25
        self._side_width = L.sidewalk + L.verge
        self._mask_road = _CellSet(cl.band(L.u_right, L.u_left), cell)
        self._mask_road_inner = _CellSet(cl.band(L.u_right + 0.6, L.u_left - 0.6), cell)
        self._mask_lanes = _CellSet(cl.band(-0.5 * L.lane_width - 0.1, L.lanes_left_edge + 0.1), cell)
        self._mask_clear = _CellSet(cl.band(L.u_right - self._side_width, L.u_left + self._side_width), cell)

    def _footprint_points(self, centre: np.ndarray, half: np.ndarray, yaw: np.ndarray, n: int = 7) -> np.ndarray:
        """(m, n*n + 4n, 2) sample points covering oriented rectangles (interior + edges)."""
        g = np.linspace(-1.0, 1.0, n)
        gx, gy = np.meshgrid(g, g, indexing="ij")
        e = np.linspace(-1.0, 1.0, 2 * n)
        ex = np.concatenate([gx.ravel(), e, e, -np.ones_like(e), np.ones_like(e)])
        ey = np.concatenate([gy.ravel(), -np.ones_like(e), np.ones_like(e), e, e])
        lx = ex[None, :] * half[:, None, 0]
        ly = ey[None, :] * half[:, None, 1]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = centre[:, None, 0] + c * lx - s * ly
        y = centre[:, None, 1] + s * lx + c * ly
        return np.stack([x, y], -1)

    def _clear_of(self, mask: _CellSet, centre: np.ndarray, half: np.ndarray, yaw: np.ndarray, shrink: float = 0.4) -> np.ndarray:
        """True where the rectangle (shrunk by ``shrink``) touches no cell of ``mask``."""
        if len(centre) == 0:
            return np.zeros(0, dtype=bool)
        pts = self._footprint_points(centre, np.maximum(np.asarray(half, dtype=np.float64) - shrink, 0.0), yaw)
        hit = mask.contains(pts.reshape(-1, 2)).reshape(pts.shape[:2])
        return ~hit.any(axis=1)

    @staticmethod
    def _greedy(xy: np.ndarray, radius: np.ndarray, taken: list[tuple[np.ndarray, np.ndarray]] | None = None) -> np.ndarray:
        """Keep items in order unless overlapping (circles) a kept one or one in ``taken``."""
        n = len(xy)
        keep = np.zeros(n, dtype=bool)
        if n == 0:
            return keep
        blocked = np.zeros(n, dtype=bool)
        if taken:
            for txy, tr in taken:
                if len(txy) == 0:
                    continue
                tt = cKDTree(txy)
                rm = float(tr.max())
                for i, nb in enumerate(tt.query_ball_point(xy, radius + rm)):
                    if nb and np.any(np.linalg.norm(txy[nb] - xy[i], axis=1) < radius[i] + tr[nb]):
                        blocked[i] = True
        tree = cKDTree(xy)
        rmax = float(radius.max())
        nbrs = tree.query_ball_point(xy, radius + rmax)
        for i in range(n):
            if blocked[i]:
                continue
            ok = True
            for j in nbrs[i]:
                if keep[j] and j != i and np.hypot(*(xy[j] - xy[i])) < radius[i] + radius[j]:
                    ok = False
                    break
            keep[i] = ok
        return keep

    # road surface -----------------------------------------------------------
    def _build_road(self) -> None:
        L, cl, rng, B = self.layout, self.cl, self._rng, self._builder
        w = L.lane_width
        marks: list[tuple[float, bool]] = []  # (u, dashed)
        if L.parking_right + L.shoulder > 0.5:
            marks.append((-0.5 * w - 0.12, False))
        for k in range(1, L.lanes):
            marks.append((0.5 * w + (k - 1) * w, True))
        if L.median > 0:
            marks.append((0.5 * w + (L.lanes - 1) * w + 0.3, False))
            marks.append((0.5 * w + (L.lanes - 1) * w + L.median - 0.3, False))
        elif L.centre_line != "none":
            marks.append((L.u_centre, L.centre_line == "dashed"))
        first_on = 0.5 * w + (L.lanes - 1) * w + L.median
        for k in range(1, L.lanes):
            marks.append((first_on + k * w, True))
        if L.parking_left + L.shoulder > 0.5:
            marks.append((L.lanes_left_edge + 0.12, False))
        half = 0.075
        knots = [L.u_right]
        kinds = []  # per strip: -1 asphalt, else index into marks
        for i, (u, _) in enumerate(sorted(marks)):
            knots += [u - half, u + half]
            kinds += [-1, i]
        knots.append(L.u_left)
        kinds.append(-1)
        marks = sorted(marks)
        u = np.array(knots)
        v, f, seg, step = meshes.extrude(cl.pos, cl.lat, cl.up, u, np.zeros_like(u))
        kinds_arr = np.array(kinds)[seg]
        s_mid = 0.5 * (cl.s[step] + cl.s[step + 1])
        dashed = np.array([d for _, d in marks] + [False])[kinds_arr]
        on = (kinds_arr >= 0) & (~dashed | (np.mod(s_mid, 9.0) < 3.0))
        base = rng.uniform(0.26, 0.33)
        patch = 0.04 * np.sin(2 * np.pi * s_mid / rng.uniform(40, 90) + rng.uniform(0, 6.3))
        refl = np.clip(base + patch + rng.normal(0.0, 0.015, len(f)), 0.05, 1.0)
        B.add(Label.ROAD, v, f[~on], refl[~on])
        B.add(Label.LANE_MARKING, v, f[on], np.clip(rng.normal(0.9, 0.05, on.sum()), 0.6, 1.0))
        # kerbs, sidewalks and verges (not inside any pass's road)
        kh, sw, vg = L.kerb, L.sidewalk, L.verge
        for side in (-1.0, 1.0):
            edge = L.u_right if side < 0 else L.u_left
            prof_u = [edge]
            prof_z = [0.0]
            labels = []
            if kh > 0:
                prof_u.append(edge)
                prof_z.append(kh)
                labels.append(Label.KERB)
            if sw > 0:
                prof_u.append(edge + side * sw)
                prof_z.append(kh)
                labels.append(Label.SIDEWALK)
            if vg > 0:
                prof_u.append(edge + side * (sw + vg))
                prof_z.append(kh)
                labels.append(Label.TERRAIN)
            # a strip of ground at the back, under the edge of the terrain heightfield's cut
            prof_u.append(edge + side * (sw + vg + 0.8))
            prof_z.append(kh - 0.01)
            labels.append(Label.TERRAIN)
            v, f, seg, step = meshes.extrude(cl.pos, cl.lat, cl.up, np.array(prof_u), np.array(prof_z))
            bad = self._mask_road_inner.contains(v)
            ok = ~bad[f].any(axis=1)
            lab = np.array(labels)[seg]
            refl_of = {Label.KERB: 0.5, Label.SIDEWALK: rng.uniform(0.35, 0.5), Label.TERRAIN: 0.5}
            for lb in sorted(set(labels)):
                m = ok & (lab == lb)
                r = np.clip(refl_of[lb] + rng.normal(0, 0.04, m.sum()), 0.05, 1.0)
                B.add(lb, v, f[m], r)

    # terrain ------------------------------------------------------------------
    def _build_terrain(self) -> None:
        L, cl, rng = self.layout, self.cl, self._rng
        R = float(self.config.terrain_radius if self.config.terrain_radius is not None else L.terrain_radius)
        cell, block = 2.0, 16.0
        per = int(block / cell)
        sub = cl.pos[::4, :2]
        nb = int(math.ceil(R / block)) + 1
        oi, oj = np.meshgrid(np.arange(-nb, nb + 1), np.arange(-nb, nb + 1), indexing="ij")
        offs = np.stack([oi.ravel(), oj.ravel()], -1) * block
        offs = offs[np.linalg.norm(offs, axis=1) <= R + block * 1.5]
        bkeys = np.floor((sub[:, None, :] + offs[None, :, :]).reshape(-1, 2) / block).astype(np.int64)
        bkeys = np.unique(bkeys, axis=0)
        ci, cj = np.meshgrid(np.arange(per), np.arange(per), indexing="ij")
        cells = (bkeys[:, None, :] * per + np.stack([ci.ravel(), cj.ravel()], -1)[None]).reshape(-1, 2)
        # vertices of all cells, deduplicated
        corner = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.int64)
        vij = (cells[:, None, :] + corner[None]).reshape(-1, 2)
        vkeys = (vij[:, 0] << 32) + (vij[:, 1] + (1 << 31))
        uk, inv = np.unique(vkeys, return_inverse=True)
        vxy = np.stack([(uk >> 32).astype(np.float64), ((uk & 0xFFFFFFFF) - (1 << 31)).astype(np.float64)], -1) * cell
        dist, idx = cl.tree.query(vxy)
        quad = inv.reshape(-1, 4)
        centre = (cells + 0.5) * cell
        cut = self._mask_road.contains(vxy)
        inside = dist <= R
        ok = inside[quad].all(axis=1) & ~cut[quad].any(axis=1) & ~self._mask_road.contains(centre)
        # heights: the nearest centreline sample's road height, cross slope (clipped), kerb level
        rel = np.concatenate([vxy, np.zeros((len(vxy), 1))], 1) - cl.pos[idx]
        u = np.einsum("ij,ij->i", rel, cl.lat[idx])
        z = cl.pos[idx, 2] + np.clip(u, -10, 10) * cl.lat[idx, 2] + L.kerb - 0.02
        if self.config.kind == "highway":
            edge = np.where(u < 0, -u + L.u_right, u - L.u_left)  # distance beyond the road edge
            amp = 2.5 * _smooth_noise(rng, 3, (150.0, 400.0))(np.stack([cl.s[idx], np.sign(u)], -1) * np.array([1.0, 500.0]))
            ditch = -0.7 * np.exp(-0.5 * ((edge - 6.0) / 1.5) ** 2)
            rise = amp * np.clip((edge - 9.0) / 25.0, 0.0, 1.0)
            z = z + np.where(edge > 0, ditch + rise, 0.0)
        elif self.config.kind == "suburban":
            edge = np.where(u < 0, -u + L.u_right, u - L.u_left)
            z = z + 1.2 * _smooth_noise(rng, 3, (60.0, 200.0))(vxy) * np.clip((edge - 20.0) / 30.0, 0.0, 1.0)
        verts = np.concatenate([vxy, z[:, None]], 1)
        q = quad[ok]
        tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        noise = _smooth_noise(rng, 4, (8.0, 40.0))
        refl_cell = np.clip(0.45 + 0.12 * noise(centre[ok]) + rng.normal(0, 0.03, ok.sum()), 0.1, 0.9)
        self._builder.add(Label.TERRAIN, verts, tri, np.concatenate([refl_cell, refl_cell]))

    # placement helpers --------------------------------------------------------
    def _s_range(self) -> tuple[float, float]:
        return float(self.cl.s[0]), float(self.cl.s[-1])

    def _runs(self, length: tuple[float, float], gap_fn, s0: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Consecutive (start, length) runs along s: lengths uniform in ``length``, gaps from gap_fn(n)."""
        lo, hi = self._s_range()
        start = lo if s0 is None else s0
        n = int((hi - start) / max(length[0], 1.0)) + 4
        ln = self._rng.uniform(length[0], length[1], n)
        gp = gap_fn(n)
        starts = start + np.concatenate([[0.0], np.cumsum(ln + gp)[:-1]]) + gp[0]
        keep = starts + ln <= hi
        return starts[keep], ln[keep]

    def _side_edge(self, side: float) -> float:
        """|u| of the outer edge of the sidewalk+verge on that side (signed)."""
        L = self.layout
        return (L.u_right - self._side_width) if side < 0 else (L.u_left + self._side_width)

    def _place_blocks(self, side: float, s_start: np.ndarray, length: np.ndarray, setback: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centres (n,3 at ground level), half extents (n,2), yaw and arc length of rectangles
        fronting the road on ``side`` at ``setback`` beyond the sidewalk edge."""
        s_mid = s_start + 0.5 * length
        u = self._side_edge(side) + side * (setback + 0.5 * depth)
        centre = self.cl.point(s_mid, u, self.layout.kerb)
        yaw = self.cl.yaw(s_mid)
        half = np.stack([0.5 * length, 0.5 * depth], -1)
        return centre, half, yaw, s_mid

    def _add_buildings(self, centre, half, yaw, height, refl, label=Label.BUILDING) -> None:
        c = centre.copy()
        bottom = c[:, 2] - 1.5
        top = c[:, 2] + height
        c[:, 2] = 0.5 * (bottom + top)
        h3 = np.concatenate([half, 0.5 * (top - bottom)[:, None]], 1)
        self._builder.add_owned(label, meshes.boxes(c, h3, yaw), refl, FACADE if label == Label.BUILDING else OPAQUE)

    def _facade_details(self, centre, half, yaw, height, side, refl) -> None:
        """Balconies / bays protruding from the road-facing facade of some buildings."""
        rng = self._rng
        n = len(centre)
        if n == 0:
            return
        k = rng.integers(0, 6, n) * (rng.random(n) < 0.6)
        owner = np.repeat(np.arange(n), k)
        if len(owner) == 0:
            return
        m = len(owner)
        along = rng.uniform(-0.8, 0.8, m) * half[owner, 0]
        w = np.minimum(rng.uniform(1.5, 4.0, m), 2 * half[owner, 0] * 0.4)
        dep = rng.uniform(0.3, 1.0, m)
        z0 = rng.uniform(1.0, 2.5, m) + rng.random(m) * np.maximum(height[owner] - 4.0, 0.0)
        hz = np.where(rng.random(m) < 0.5, rng.uniform(0.15, 0.3, m), rng.uniform(1.0, 2.5, m))
        # road-facing facade: local -y*side... the local y axis is the road's left
        off = -side * (half[owner, 1] + 0.5 * dep - 0.05)
        yw = yaw[owner]
        cx = centre[owner, 0] + np.cos(yw) * along - np.sin(yw) * off
        cy = centre[owner, 1] + np.sin(yw) * along + np.cos(yw) * off
        cz = centre[owner, 2] + z0 + 0.5 * hz
        c = np.stack([cx, cy, cz], -1)
        h3 = np.stack([0.5 * w, 0.5 * dep, 0.5 * hz], -1)
        self._builder.add_owned(Label.BUILDING, meshes.boxes(c, h3, yw), np.clip(refl[owner] + rng.normal(0, 0.08, m), 0.05, 0.95))

    def _add_trees(self, base: np.ndarray, trunk_h: np.ndarray, crown_r: np.ndarray, crown_h: np.ndarray) -> None:
        rng = self._rng
        n = len(base)
        if n == 0:
            return
        r_trunk = rng.uniform(0.12, 0.25, n)
        self._builder.add_owned(Label.TRUNK, meshes.prisms(base + np.array([0, 0, -0.3]), r_trunk, trunk_h + 0.3 + 0.6 * crown_h, sides=7), np.clip(rng.normal(0.3, 0.05, n), 0.05, 1))
        c = base.copy()
        c[:, 2] += trunk_h + crown_h
        radii = np.stack([crown_r * rng.uniform(0.85, 1.15, n), crown_r * rng.uniform(0.85, 1.15, n), crown_h], -1)
        bumps = rng.uniform(0.8, 1.15, (n, meshes.N_BUMPS))
        self._builder.add_owned(Label.VEGETATION, meshes.ellipsoids(c, radii, bumps), np.clip(rng.normal(0.55, 0.08, n), 0.1, 0.95))

    def _street_trees(self, density: float, spacing: tuple[float, float], u_off: float, lined_p: float, crown_base=(3.0, 4.5)) -> list[np.ndarray]:
        """Rows of trees along the sidewalks on tree-lined stretches; returns the trunk xy."""
        rng, L = self._rng, self.layout
        out = []
        if density <= 0:
            return out
        lo, hi = self._s_range()
        for side in (-1.0, 1.0):
            edge = L.u_right if side < 0 else L.u_left
            mean_sp = 0.5 * (spacing[0] + spacing[1])
            p_line = min(1.0, density * mean_sp / 100.0 / max(lined_p, 1e-6)) * lined_p
            blocks = np.arange(lo, hi, 60.0)
            lined = rng.random(len(blocks)) < p_line
            s = []
            for b0, on in zip(blocks, lined):
                if on:
                    sp = rng.uniform(*spacing)
                    s.append(np.arange(b0 + rng.uniform(0, sp), min(b0 + 60.0, hi), sp))
            if not s:
                continue
            s = np.concatenate(s)
            u = edge + side * (u_off + rng.uniform(-0.1, 0.1, len(s)))
            base = self.cl.point(s, u, L.kerb)
            ok = self._clear_of(self._mask_road, base[:, :2], np.full((len(s), 2), 0.6), np.zeros(len(s)))
            keep = self._greedy(base[ok, :2], np.full(ok.sum(), 1.5), self._taken.get("street"))
            base = base[ok][keep]
            n = len(base)
            self._add_trees(base, rng.uniform(*crown_base, n), rng.uniform(1.8, 3.5, n), rng.uniform(1.8, 3.2, n))
            self._taken.setdefault("street", []).append((base[:, :2], np.full(n, 0.5)))
            out.append(base[:, :2])
        return out

    def _lamps(self, density: float, u_off: float, both: bool = True) -> None:
        rng, L = self._rng, self.layout
        if density <= 0:
            return
        lo, hi = self._s_range()
        for side in ((-1.0, 1.0) if both else (-1.0,)):
            edge = L.u_right if side < 0 else L.u_left
            sp = 100.0 / density
            s = np.arange(lo + rng.uniform(0, sp), hi, sp)
            s = s + rng.uniform(-2.0, 2.0, len(s))
            u = edge + side * u_off
            base = self.cl.point(s, np.full(len(s), u), L.kerb)
            ok = self._clear_of(self._mask_road, base[:, :2], np.full((len(s), 2), 0.3), np.zeros(len(s)))
            keep = self._greedy(base[ok, :2], np.full(ok.sum(), 0.4), self._taken.get("street"))
            base, s = base[ok][keep], s[ok][keep]
            n = len(base)
            if n == 0:
                continue
            h = rng.uniform(6.0, 9.0, n)
            self._builder.add_owned(Label.POLE, meshes.prisms(base - np.array([0, 0, 0.2]), np.full(n, 0.1), h + 0.2, sides=6), np.full(n, 0.35))
            # an arm reaching over the road and a lamp head
            _, tan, lat, _ = self.cl.frame(s)
            yaw = np.arctan2(lat[:, 1], lat[:, 0])
            arm = 1.6
            c = base + (-side) * 0.5 * arm * lat + np.array([0, 0, 1.0]) * h[:, None]
            self._builder.add_owned(Label.POLE, meshes.boxes(c, np.tile([0.5 * arm, 0.06, 0.06], (n, 1)), yaw), np.full(n, 0.35))
            c2 = base + (-side) * arm * lat + np.array([0, 0, 1.0]) * (h[:, None] - 0.1)
            self._builder.add_owned(Label.POLE, meshes.boxes(c2, np.tile([0.35, 0.18, 0.1], (n, 1)), yaw), np.full(n, 0.6))
            self._taken.setdefault("street", []).append((base[:, :2], np.full(n, 0.3)))

    def _signs(self, per100: float, u_off: float, big: bool = False) -> None:
        rng, L = self._rng, self.layout
        if per100 <= 0:
            return
        lo, hi = self._s_range()
        for side in (-1.0, 1.0):
            edge = L.u_right if side < 0 else L.u_left
            n = rng.poisson(per100 * (hi - lo) / 100.0)
            s = np.sort(rng.uniform(lo, hi, n))
            base = self.cl.point(s, np.full(n, edge + side * u_off), L.kerb)
            ok = self._clear_of(self._mask_road, base[:, :2], np.full((n, 2), 0.3), np.zeros(n))
            keep = self._greedy(base[ok, :2], np.full(ok.sum(), 0.5), self._taken.get("street"))
            base, s = base[ok][keep], s[ok][keep]
            n = len(base)
            if n == 0:
                continue
            yaw = self.cl.yaw(s)
            if big:
                w, hgt, z0 = rng.uniform(2.5, 4.0, n), rng.uniform(1.5, 2.5, n), rng.uniform(2.0, 3.5, n)
            else:
                w, hgt, z0 = rng.uniform(0.6, 0.9, n), rng.uniform(0.6, 0.9, n), rng.uniform(2.0, 2.6, n)
            self._builder.add_owned(Label.POLE, meshes.prisms(base - np.array([0, 0, 0.2]), np.full(n, 0.04 if not big else 0.1), z0 + hgt + 0.2, sides=6), np.full(n, 0.35))
            c = base + np.array([0, 0, 1.0]) * (z0 + 0.5 * hgt)[:, None]
            self._builder.add_owned(Label.SIGN, meshes.boxes(c, np.stack([np.full(n, 0.03), 0.5 * w, 0.5 * hgt], -1), yaw), np.clip(rng.normal(0.9, 0.05, n), 0.6, 1.0))
            self._taken.setdefault("street", []).append((base[:, :2], np.full(n, 0.4)))

    def _vehicle_shapes(self, n: int, trucks: float = 0.0) -> dict[str, np.ndarray]:
        """Random car / van / truck dimensions (vehicle frame: x forward, z up from the road)."""
        rng = self._rng
        kind = rng.choice(3, n, p=[0.86 - trucks, 0.14, trucks]) if n else np.zeros(0, int)
        L = np.where(kind == 0, rng.uniform(3.9, 4.9, n), np.where(kind == 1, rng.uniform(4.8, 5.9, n), rng.uniform(8.0, 13.0, n)))
        W = np.where(kind == 0, rng.uniform(1.7, 1.9, n), np.where(kind == 1, rng.uniform(1.9, 2.05, n), np.full(n, 2.5)))
        z0 = np.where(kind == 2, 0.5, rng.uniform(0.2, 0.32, n))
        z1 = np.where(kind == 0, rng.uniform(0.9, 1.05, n), np.where(kind == 1, rng.uniform(1.9, 2.4, n), rng.uniform(3.2, 3.9, n)))
        cab = kind == 0
        cab_len = L * rng.uniform(0.45, 0.58, n)
        cab_x = rng.uniform(-0.15, 0.0, n) * L  # cabin centre, a little behind the middle
        cab_z = z1 + rng.uniform(0.42, 0.55, n)
        refl = np.clip(rng.choice([0.08, 0.25, 0.45, 0.7], n, p=[0.25, 0.3, 0.25, 0.2]) + rng.normal(0, 0.05, n), 0.03, 0.95)
        return dict(kind=kind, length=L, width=W, z0=z0, z1=z1, cab=cab, cab_len=cab_len, cab_x=cab_x, cab_z=cab_z, refl=refl)

    def _vehicle_boxes(self, shape: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(owner, centre (vehicle frame), half extents, reflectivity) of each vehicle's boxes."""
        n = len(shape["length"])
        body_c = np.stack([np.zeros(n), np.zeros(n), 0.5 * (shape["z0"] + shape["z1"])], -1)
        body_h = np.stack([0.5 * shape["length"], 0.5 * shape["width"], 0.5 * (shape["z1"] - shape["z0"])], -1)
        m = shape["cab"]
        cab_c = np.stack([shape["cab_x"], np.zeros(n), 0.5 * (shape["z1"] + shape["cab_z"])], -1)[m]
        cab_h = np.stack([0.5 * shape["cab_len"], 0.5 * shape["width"] - 0.08, 0.5 * (shape["cab_z"] - shape["z1"])], -1)[m]
        owner = np.concatenate([np.arange(n), np.flatnonzero(m)])
        centre = np.concatenate([body_c, cab_c])
        half = np.concatenate([body_h, cab_h])
        refl = np.concatenate([shape["refl"], np.full(m.sum(), 0.12)])
        material = np.concatenate([np.zeros(n, np.uint8), np.full(m.sum(), GLASS, np.uint8)])
        return owner, centre, half, refl, material

    def _parked_cars(self, density: float) -> None:
        rng, L = self._rng, self.layout
        if density <= 0:
            return
        lo, hi = self._s_range()
        slot = 6.3
        for side, width in ((-1.0, L.parking_right), (1.0, L.parking_left)):
            if width <= 0:
                continue
            s = np.arange(lo, hi, slot) + rng.uniform(-0.4, 0.4, len(np.arange(lo, hi, slot)))
            # runs of parked cars: a slowly varying occupancy
            occ = np.clip(density * slot / 100.0 * (1.0 + 0.8 * np.sin(2 * np.pi * s / rng.uniform(80, 200) + rng.uniform(0, 6.3))), 0.0, 0.95)
            s = s[rng.random(len(s)) < occ]
            n = len(s)
            if n == 0:
                continue
            shape = self._vehicle_shapes(n)
            kerb = L.u_right if side < 0 else L.u_left
            u = kerb - side * (0.5 * shape["width"] + rng.uniform(0.1, 0.45, n))
            pos = self.cl.point(s, u)
            yaw = self.cl.yaw(s) + rng.normal(0, 0.03, n) + np.where(rng.random(n) < (0.5 if side > 0 else 0.05), np.pi, 0.0)
            half2 = np.stack([0.5 * shape["length"] - 0.2, 0.5 * shape["width"] - 0.1], -1)
            ok = self._clear_of(self._mask_lanes, pos[:, :2], half2, yaw)
            keep = np.zeros(n, dtype=bool)
            keep[ok] = self._greedy(pos[ok, :2], 0.5 * shape["length"][ok] * 0.9, self._taken.get("parked"))
            sel = np.flatnonzero(keep)
            if len(sel) == 0:
                continue
            sub = {k: v[sel] for k, v in shape.items()}
            owner, c_loc, h, refl, mat = self._vehicle_boxes(sub)
            yw = yaw[sel][owner]
            p = pos[sel][owner]
            cx = p[:, 0] + np.cos(yw) * c_loc[:, 0] - np.sin(yw) * c_loc[:, 1]
            cy = p[:, 1] + np.sin(yw) * c_loc[:, 0] + np.cos(yw) * c_loc[:, 1]
            cz = p[:, 2] + c_loc[:, 2]
            self._builder.add_owned(Label.PARKED_CAR, meshes.boxes(np.stack([cx, cy, cz], -1), h, yw), refl, mat)
            self._taken.setdefault("parked", []).append((pos[sel, :2], 0.5 * shape["length"][sel]))

    # kinds ----------------------------------------------------------------------
    def _rows_of_buildings(self, side, length, gap_fn, setback_fn, depth, height, refl_rng, mask, details=True, roofs=False, wall_h=None):
        rng = self._rng
        s0, ln = self._runs(length, gap_fn)
        n = len(s0)
        if n == 0 or self.config.buildings <= 0:
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        if self.config.buildings < 1.0:
            m = rng.random(n) < self.config.buildings
            s0, ln = s0[m], ln[m]
            n = len(s0)
        dep = rng.uniform(*depth, n)
        sb = setback_fn(n)
        centre, half, yaw, s_mid = self._place_blocks(side, s0, ln, sb, dep)
        ok = self._clear_of(mask, centre[:, :2], half, yaw)
        radius = 0.45 * np.minimum(half[:, 0], half[:, 1]) * 2
        keep = np.zeros(n, dtype=bool)
        keep[ok] = self._greedy(centre[ok, :2], radius[ok], self._taken.get("building"))
        centre, half, yaw, s_mid = centre[keep], half[keep], yaw[keep], s_mid[keep]
        n = len(centre)
        h = rng.uniform(*height, n) if wall_h is None else rng.uniform(*wall_h, n)
        refl = np.clip(rng.uniform(*refl_rng, n), 0.05, 0.95)
        self._add_buildings(centre, half, yaw, h, refl)
        if roofs and n:
            rc = centre.copy()
            rc[:, 2] += h
            rise = rng.uniform(1.5, 3.2, n)
            self._builder.add_owned(Label.BUILDING, meshes.gable_roofs(rc, half + 0.4, yaw, rise), np.clip(rng.uniform(0.15, 0.4, n), 0.05, 1))
        if details:
            self._facade_details(centre, half, yaw, h, side, refl)
        self._taken.setdefault("building", []).append((centre[:, :2], radius[keep]))
        return centre[:, :2], s_mid, half, yaw, h

    def _build_urban(self) -> None:
        rng = self._rng
        self._taken: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

        def gaps(n):
            g = np.where(rng.random(n) < 0.55, 0.0, rng.uniform(1.0, 8.0, n))
            return np.where(rng.random(n) < 0.06, rng.uniform(10.0, 18.0, n), g)

        def setback(n):
            return np.where(rng.random(n) < 0.7, rng.uniform(0.0, 1.0, n), rng.uniform(2.0, 6.0, n))

        self._street_trees(self.config.density("trees"), (8.0, 13.0), 1.0, 0.5)
        self._lamps(self.config.density("poles"), 0.5)
        self._signs(1.0, 0.4)
        self._parked_cars(self.config.density("parked_cars"))
        for side in (-1.0, 1.0):
            self._rows_of_buildings(side, (10.0, 35.0), gaps, setback, (10.0, 20.0), (8.0, 24.0), (0.2, 0.7), self._mask_clear)
            # walls in some gaps, at the back of the sidewalk
            s0, ln = self._runs((3.0, 12.0), lambda n: rng.uniform(10.0, 60.0, n))
            n = len(s0)
            if n:
                centre, half, yaw, _ = self._place_blocks(side, s0, ln, np.full(n, 0.2), np.full(n, 0.3))
                ok = self._clear_of(self._mask_clear, centre[:, :2], half, yaw)
                keep = np.zeros(n, dtype=bool)
                keep[ok] = self._greedy(centre[ok, :2], np.full(ok.sum(), 0.3), self._taken.get("building"))
                hgt = rng.uniform(1.2, 3.0, keep.sum())
                c = centre[keep].copy()
                c[:, 2] += 0.5 * hgt - 0.25
                self._builder.add_owned(Label.WALL, meshes.boxes(c, np.concatenate([half[keep], 0.5 * hgt[:, None] + 0.25], 1), yaw[keep]), np.clip(rng.uniform(0.3, 0.6, keep.sum()), 0, 1))
            # a second row of taller buildings behind
            self._rows_of_buildings(side, (15.0, 40.0), lambda n: rng.uniform(0.0, 10.0, n), lambda n: rng.uniform(22.0, 45.0, n), (10.0, 25.0), (10.0, 30.0), (0.2, 0.7), self._mask_clear, details=False)
            # and a backdrop of blocks further out, seen through the gaps
            self._rows_of_buildings(side, (20.0, 50.0), lambda n: rng.uniform(0.0, 6.0, n), lambda n: rng.uniform(50.0, 80.0, n), (15.0, 30.0), (12.0, 35.0), (0.2, 0.7), self._mask_clear, details=False)

    def _build_suburban(self) -> None:
        rng, L = self._rng, self.layout
        self._taken: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

        def gaps(n):
            g = rng.uniform(4.0, 14.0, n)
            return np.where(rng.random(n) < 0.05, rng.uniform(10.0, 16.0, n), g)

        self._street_trees(0.4 * self.config.density("trees"), (10.0, 16.0), 0.8, 0.4)
        self._lamps(self.config.density("poles"), 0.4, both=False)
        self._signs(0.5, 0.4)
        self._parked_cars(self.config.density("parked_cars"))
        houses = []
        for side in (-1.0, 1.0):
            xy, s_mid, half, yaw, h = self._rows_of_buildings(side, (8.0, 14.0), gaps, lambda n: rng.uniform(3.0, 9.0, n), (8.0, 12.0), (3.0, 6.0), (0.25, 0.7), self._mask_clear, details=False, roofs=True, wall_h=(3.0, 6.0))
            houses.append((xy, half, yaw))
            # fences / hedges along the property fronts
            s0, ln = self._runs((6.0, 14.0), lambda n: rng.uniform(2.5, 5.0, n))
            n = len(s0)
            if n:
                hedge = rng.random(n) < 0.35
                present = rng.random(n) < 0.6
                dep = np.where(hedge, rng.uniform(0.6, 1.0, n), 0.05)
                centre, half2, yaw2, _ = self._place_blocks(side, s0, ln, np.full(n, 0.3), dep)
                ok = present & self._clear_of(self._mask_clear, centre[:, :2], half2, yaw2)
                hgt = np.where(hedge, rng.uniform(1.0, 2.0, n), rng.uniform(0.9, 1.5, n))
                c = centre.copy()
                c[:, 2] += 0.5 * hgt - 0.1
                h3 = np.concatenate([half2, 0.5 * hgt[:, None] + 0.1], 1)
                for is_hedge, lab, refl in ((True, Label.VEGETATION, 0.5), (False, Label.FENCE, 0.4)):
                    m = ok & (hedge == is_hedge)
                    self._builder.add_owned(lab, meshes.boxes(c[m], h3[m], yaw2[m]), np.clip(refl + rng.normal(0, 0.08, m.sum()), 0.05, 1))
            # a sparse second row
            self._rows_of_buildings(side, (8.0, 14.0), lambda n: rng.uniform(8.0, 30.0, n), lambda n: rng.uniform(22.0, 40.0, n), (8.0, 12.0), (3.0, 6.0), (0.25, 0.7), self._mask_clear, details=False, roofs=True, wall_h=(3.0, 6.0))
        # yard trees: random positions in the front and back yards, away from houses
        dens = 0.6 * self.config.density("trees")
        lo, hi = self._s_range()
        occupied = []
        for xy, half, yaw in houses:
            if len(xy):
                occupied.append(self._footprint_points(xy, half + 1.0, yaw, n=9).reshape(-1, 2))
        occ = _CellSet(np.concatenate(occupied) if occupied else np.zeros((0, 2)), 0.5)
        for side in (-1.0, 1.0):
            n = rng.poisson(dens * (hi - lo) / 100.0)
            s = rng.uniform(lo, hi, n)
            u = self._side_edge(side) + side * rng.uniform(1.5, 35.0, n)
            base = self.cl.point(s, u, L.kerb)
            ok = self._clear_of(self._mask_clear, base[:, :2], np.full((n, 2), 1.0), np.zeros(n)) & ~occ.contains(base[:, :2])
            keep = np.zeros(n, dtype=bool)
            keep[ok] = self._greedy(base[ok, :2], np.full(ok.sum(), 2.0), self._taken.get("yard"))
            b = base[keep]
            m = len(b)
            self._add_trees(b, rng.uniform(1.5, 3.5, m), rng.uniform(1.5, 4.0, m), rng.uniform(1.5, 4.0, m))
            self._taken.setdefault("yard", []).append((b[:, :2], np.full(m, 1.0)))

    def _build_corridor(self) -> None:
        rng, L, cl = self._rng, self.layout, self.cl
        self._taken: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        ur, ul = L.u_right - L.sidewalk, L.u_left + L.sidewalk
        wall_h = rng.uniform(4.2, 4.8)
        rise = rng.uniform(1.0, 1.8)
        a = np.linspace(np.pi, 0.0, 13)
        mid, halfw = 0.5 * (ur + ul), 0.5 * (ul - ur)
        arc_u = mid + halfw * np.cos(a)
        arc_z = wall_h + rise * np.sin(a)
        prof_u = np.concatenate([[ur, ur], arc_u[1:-1], [ul, ul]])
        prof_z = np.concatenate([[L.kerb - 0.05, wall_h], arc_z[1:-1], [wall_h, L.kerb - 0.05]])
        v, f, seg, step = meshes.extrude(cl.pos, cl.lat, cl.up, prof_u, prof_z)
        # drop the walls where they would stand in another pass's road (the ceiling spans it)
        low = np.tile(prof_z < 2.0, len(cl.pos))
        bad = self._mask_road_inner.contains(v) & low
        ok = ~bad[f].any(axis=1)
        refl = np.clip(rng.uniform(0.45, 0.6) + rng.normal(0, 0.03, len(f)), 0.05, 1)
        self._builder.add(Label.TUNNEL, v, f[ok], refl[ok])
        # ceiling lamps and rare wall signs: the only features along the axis
        lo, hi = self._s_range()
        sp = rng.uniform(20.0, 30.0)
        s = np.arange(lo + rng.uniform(0, sp), hi, sp)
        n = len(s)
        c = cl.point(s, np.full(n, mid), wall_h + rise - 0.25)
        yaw = cl.yaw(s)
        self._builder.add_owned(Label.POLE, meshes.boxes(c, np.tile([0.6, 0.15, 0.08], (n, 1)), yaw), np.full(n, 0.7))
        n = rng.poisson((hi - lo) / 150.0)
        s = rng.uniform(lo, hi, n)
        side = np.where(rng.random(n) < 0.5, -1.0, 1.0)
        u = np.where(side < 0, ur + 0.06, ul - 0.06)
        c = cl.point(s, u, rng.uniform(1.5, 3.0, n))
        self._builder.add_owned(Label.SIGN, meshes.boxes(c, np.tile([0.6, 0.05, 0.35], (n, 1)), cl.yaw(s)), np.full(n, 0.9))

    def _build_highway(self) -> None:
        rng, L, cl = self._rng, self.layout, self.cl
        self._taken: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        # median jersey barrier
        um = L.u_centre
        prof_u = um + np.array([-0.3, -0.2, -0.08, 0.08, 0.2, 0.3])
        prof_z = np.array([-0.02, 0.25, 0.81, 0.81, 0.25, -0.02])
        v, f, _, _ = meshes.extrude(cl.pos, cl.lat, cl.up, prof_u, prof_z)
        self._builder.add(Label.BARRIER, v, f, np.clip(0.5 + rng.normal(0, 0.03, len(f)), 0, 1))
        # guard rails on posts outside both shoulders
        lo, hi = self._s_range()
        for side in (-1.0, 1.0):
            ug = (L.u_right - 0.6) if side < 0 else (L.u_left + 0.6)
            v, f, _, _ = meshes.extrude(cl.pos, cl.lat, cl.up, np.array([ug, ug]), np.array([0.5, 0.82]))
            bad = self._mask_road_inner.contains(v)
            ok = ~bad[f].any(axis=1)
            self._builder.add(Label.BARRIER, v, f[ok], np.clip(0.7 + rng.normal(0, 0.03, ok.sum()), 0, 1))
            s = np.arange(lo, hi, 4.0)
            n = len(s)
            base = cl.point(s, np.full(n, ug + side * 0.12), 0.4)
            yaw = cl.yaw(s)
            okp = self._clear_of(self._mask_road, base[:, :2], np.full((n, 2), 0.05), yaw)
            self._builder.add_owned(Label.POLE, meshes.boxes(base[okp], np.tile([0.05, 0.08, 0.45], (okp.sum(), 1)), yaw[okp]), np.full(okp.sum(), 0.4))
        # lamp posts in the median on lit stretches
        if self.config.density("poles") > 0:
            sp = 100.0 / self.config.density("poles")
            s = np.arange(lo + rng.uniform(0, sp), hi, sp)
            lit = np.sin(2 * np.pi * s / rng.uniform(500, 1500) + rng.uniform(0, 6.3)) > -0.2
            s = s[lit]
            n = len(s)
            base = cl.point(s, np.full(n, um), 0.8)
            h = rng.uniform(10.0, 12.0, n)
            self._builder.add_owned(Label.POLE, meshes.prisms(base, np.full(n, 0.13), h, sides=6), np.full(n, 0.35))
        self._signs(0.3, 2.5, big=True)
        # gantries across the carriageways
        n = rng.poisson((hi - lo) / 800.0)
        s = rng.uniform(lo, hi, n)
        for si in s:
            pr = cl.point(np.array([si, si]), np.array([L.u_right - 1.5, L.u_left + 1.5]))
            if self._mask_road.contains(pr).any():
                continue
            self._builder.add_owned(Label.POLE, meshes.prisms(pr, np.full(2, 0.25), np.full(2, 7.5)), np.full(2, 0.4))
            c = cl.point(np.array([si]), np.array([0.5 * (L.u_right + L.u_left)]), 6.8)
            self._builder.add_owned(Label.SIGN, meshes.boxes(c, np.array([[0.3, 0.5 * (L.u_left - L.u_right) + 1.5, 0.8]]), cl.yaw(np.array([si]))), np.full(1, 0.8))
        # noise walls on some stretches
        for side in (-1.0, 1.0):
            s0, ln = self._runs((100.0, 400.0), lambda k: rng.uniform(300.0, 1500.0, k))
            for a, l in zip(s0, ln):
                sel = (cl.s >= a) & (cl.s <= a + l)
                if sel.sum() < 2:
                    continue
                uw = (L.u_right - L.verge - 1.0) if side < 0 else (L.u_left + L.verge + 1.0)
                v, f, _, _ = meshes.extrude(cl.pos[sel], cl.lat[sel], cl.up[sel], np.array([uw, uw]), np.array([-0.5, rng.uniform(3.0, 4.5)]))
                bad = self._mask_clear.contains(v)
                ok = ~bad[f].any(axis=1)
                self._builder.add(Label.WALL, v, f[ok], np.clip(rng.uniform(0.3, 0.5) + rng.normal(0, 0.02, ok.sum()), 0, 1))
        # clusters of trees in the open
        dens = self.config.density("trees")
        for side in (-1.0, 1.0):
            nc = rng.poisson(dens / 5.0 * (hi - lo) / 100.0)
            s_c = rng.uniform(lo, hi, nc)
            u_c = self._side_edge(side) + side * rng.uniform(8.0, 60.0, nc)
            k = rng.integers(3, 9, nc)
            s = np.repeat(s_c, k) + rng.normal(0, 6.0, k.sum())
            u = np.repeat(u_c, k) + rng.normal(0, 4.0, k.sum())
            base = cl.point(s, u, 0.0)
            n = len(base)
            ok = self._clear_of(self._mask_clear, base[:, :2], np.full((n, 2), 1.0), np.zeros(n))
            keep = np.zeros(n, dtype=bool)
            keep[ok] = self._greedy(base[ok, :2], np.full(ok.sum(), 1.8), self._taken.get("yard"))
            b = base[keep]
            m = len(b)
            # trees stand on the terrain, which may be raised/lowered: bury trunks deeper
            b[:, 2] -= 3.0
            self._add_trees(b, rng.uniform(4.5, 6.5, m), rng.uniform(2.0, 4.0, m), rng.uniform(2.0, 4.0, m))
            self._taken.setdefault("yard", []).append((b[:, :2], np.full(m, 1.0)))

    # moving vehicles ---------------------------------------------------------------
    def _build_vehicles(self) -> None:
        """Traffic: per lane a constant speed, vehicles spaced >= 8 m apart, both directions.

        A vehicle's position is its distance along its lane's own polyline (the centreline
        offset by the lane's ``u``), so its world speed is its speed on curves too."""
        rng, L, cl = self._rng, self.layout, self.cl
        traffic = self.config.density("traffic")
        same, oncoming = L.lane_centres()
        lanes = [(u, 1.0) for u in same] + [(u, -1.0) for u in oncoming]
        self._lane_u = np.array([u for u, _ in lanes])
        self._lane_len = []
        for u, _ in lanes:
            path = cl.pos + u * cl.lat
            self._lane_len.append(np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]))
        d0s, vel, lane_ids, us = [], [], [], []
        span = float(cl.s[-1] - cl.s[0])
        total = traffic * span / 100.0
        for j, (u, direction) in enumerate(lanes):
            n_lane = total / len(lanes)
            if n_lane <= 0:
                continue
            length = float(self._lane_len[j][-1])
            speed = rng.uniform(*L.vehicle_speed)
            n = int(rng.poisson(n_lane))
            if n == 0 or length <= 0:
                continue
            gaps = 8.0 + rng.exponential(max(length / n_lane - 8.0, 1.0), n)
            d0s.append(np.mod(rng.uniform(0, length) + np.cumsum(gaps), length))
            vel.append(np.full(n, direction * speed))
            lane_ids.append(np.full(n, j))
            us.append(rng.normal(0, 0.15, n))
        cat = (lambda xs, dt: np.concatenate(xs) if xs else np.zeros(0, dtype=dt))
        d0, v, lane, du = cat(d0s, float), cat(vel, float), cat(lane_ids, np.int64), cat(us, float)
        shape = self._vehicle_shapes(len(d0), trucks=0.2 if self.config.kind == "highway" else 0.03)
        owner, c_loc, half, refl, mat = self._vehicle_boxes(shape)
        self.vehicles = dict(d0=d0, velocity=v, lane=lane, u=self._lane_u[lane] + du if len(lane) else du,
                             length=shape["length"], width=shape["width"])
        self._veh_box = dict(owner=owner, centre=c_loc, half=half, refl=refl.astype(np.float32), material=mat)
        self._veh_radius = np.zeros(len(d0))
        if len(owner):
            ext = np.linalg.norm(np.abs(c_loc) + half, axis=1)
            np.maximum.at(self._veh_radius, owner, ext)

    def vehicle_poses(self, time: float | np.ndarray, index: np.ndarray | None = None) -> np.ndarray:
        """World poses (..., 4, 4) of the moving vehicles at ``time`` (x forward, z up, on the
        road): all of them at one time, or vehicle ``index[j]`` at ``time[j]``."""
        veh = self.vehicles
        idx = np.arange(len(veh["d0"])) if index is None else np.asarray(index)
        t = np.broadcast_to(np.asarray(time, dtype=np.float64), idx.shape)
        shape = idx.shape
        idx, t = idx.reshape(-1), t.reshape(-1)
        s = np.empty(len(idx))
        for j in np.unique(veh["lane"][idx]) if len(idx) else []:
            m = veh["lane"][idx] == j
            table = self._lane_len[j]
            ell = np.mod(veh["d0"][idx[m]] + veh["velocity"][idx[m]] * t[m], table[-1])
            s[m] = np.interp(ell, table, self.cl.s)
        pos, tan, lat, _ = self.cl.frame(s)
        pos = pos + veh["u"][idx][:, None] * lat
        fwd = _normalize(np.concatenate([tan[:, :2], np.zeros((len(tan), 1))], 1))
        fwd = fwd * np.where(veh["velocity"][idx] < 0, -1.0, 1.0)[:, None]
        T = np.zeros((len(pos), 4, 4))
        T[:, :3, 0] = fwd
        T[:, :3, 1] = np.stack([-fwd[:, 1], fwd[:, 0], np.zeros(len(fwd))], -1)
        T[:, 2, 2] = 1.0
        T[:, :3, 3] = pos + self.origin
        T[:, 3, 3] = 1.0
        return T.reshape(shape + (4, 4))

    # finish ---------------------------------------------------------------------------
    def _finish(self) -> None:
        scene = o3d.t.geometry.RaycastingScene()
        refl_parts, label_parts, mat_parts, offsets = [], [], [], []
        n_tri = 0
        self._geometry_labels = []
        for label in sorted(self._builder.parts):
            parts = self._builder.parts[label]
            v, f = meshes.merge([(p[0], p[1]) for p in parts])
            refl = np.concatenate([p[2] for p in parts])
            mat = np.concatenate([p[3] for p in parts])
            if len(f) == 0:
                continue
            gid = scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
                                      o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.uint32)))
            while len(offsets) <= gid:
                offsets.append(n_tri)
            offsets[gid] = n_tri
            self._geometry_labels.append(label)
            refl_parts.append(refl.astype(np.float32))
            label_parts.append(np.full(len(f), label, dtype=np.uint8))
            mat_parts.append(mat)
            n_tri += len(f)
        self._rc = scene
        self._geom_offset = np.array(offsets + [n_tri], dtype=np.int64)
        self._prim_refl = np.concatenate(refl_parts) if refl_parts else np.zeros(0, np.float32)
        self._prim_label = np.concatenate(label_parts) if label_parts else np.zeros(0, np.uint8)
        self._prim_material = np.concatenate(mat_parts) if mat_parts else np.zeros(0, np.uint8)
        self.n_triangles = n_tri
        counts = np.bincount(self._prim_label, minlength=len(Label))
        self.triangles_per_label = {LABELS[i]: int(c) for i, c in enumerate(counts) if c}

    # ------------------------------------------------------------------------- casting
    def summary(self) -> dict:
        return {
            "kind": self.config.kind,
            "triangles": self.n_triangles,
            "triangles_per_label": self.triangles_per_label,
            "moving_vehicles": int(len(self.vehicles["d0"])),
            "road_length_m": float(self.cl.s[-1] - self.cl.s[0]),
            "build_seconds": round(self.build_seconds, 3),
        }
