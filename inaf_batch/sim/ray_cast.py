"""Rays against a built scene: the static world in one Open3D (Embree) ``cast_rays`` call, then
the moving vehicles, analytic boxes posed at each ray's own time, and the world-space textures
that modulate the albedo and turn facade windows into glass. The casting half of
:class:`inaf_batch.sim.scene.Scene`, which builds what these methods read: the ray-casting scene
(``_rc``) and its per-triangle tables, the vehicles and their boxes."""

from __future__ import annotations

import math

import numpy as np
import open3d as o3d

from inaf_batch.sim.layout import FACADE, GLASS, OPAQUE, Label, RayHits


class RayCasting:
    """Mixed into ``Scene``: it holds no state of its own."""

    def cast(self, origins: np.ndarray, directions: np.ndarray, time: float | np.ndarray) -> RayHits:
        """First hits of rays (world frame, (M, 3) each, unit ``directions``) with the static
        world (one Open3D ``cast_rays`` call) and the moving vehicles at ``time`` (s, the
        trajectory's clock: a scalar, or one per ray as a rolling sweep needs)."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} differ")
        m = len(o)
        times = np.broadcast_to(np.asarray(time, dtype=np.float64), (m,))
        ol = o - self.origin
        rays = np.empty((m, 6), dtype=np.float32)
        rays[:, :3] = ol
        rays[:, 3:] = d
        ans = self._rc.cast_rays(o3d.core.Tensor(rays))
        dist = ans["t_hit"].numpy().astype(np.float32, copy=True)
        normal = ans["primitive_normals"].numpy().astype(np.float32, copy=True)
        hit = np.isfinite(dist)
        gid = ans["geometry_ids"].numpy()
        pid = ans["primitive_ids"].numpy()
        refl = np.zeros(m, dtype=np.float32)
        label = np.zeros(m, dtype=np.uint8)
        material = np.zeros(m, dtype=np.uint8)
        if np.any(hit):
            prim = self._geom_offset[gid[hit].astype(np.int64)] + pid[hit].astype(np.int64)
            refl[hit] = self._prim_refl[prim]
            label[hit] = self._prim_label[prim]
            material[hit] = self._prim_material[prim]
            self._texture(ol, d, dist, normal, refl, label, material)
        normal[~hit] = 0.0
        dynamic = np.zeros(m, dtype=bool)
        if len(self.vehicles["d0"]) and m:
            self._cast_vehicles(ol, d, times, dist, normal, refl, label, dynamic, material)
        flip = (normal[:, 0] * d[:, 0] + normal[:, 1] * d[:, 1] + normal[:, 2] * d[:, 2]) > 0
        normal[flip] *= -1.0
        return RayHits(dist, normal, refl, dynamic, label, material)

    # Fixed surface textures in world coordinates (the same in every frame): albedo variation on
    # the ground and facades, and a grid of windows on building walls.
    _TEX_K = np.array([[0.61, 0.13], [-0.21, 1.37], [2.9, -1.1], [-1.7, -3.3]])
    _TEX_PH = np.array([0.3, 1.9, 4.1, 5.3])

    def _texture(self, o, d, dist, normal, refl, label, material) -> None:
        idx = np.flatnonzero(np.isfinite(dist))
        p = o[idx] + dist[idx, None].astype(np.float64) * d[idx]
        lab = label[idx]
        ground = np.isin(lab, (Label.ROAD, Label.LANE_MARKING, Label.SIDEWALK, Label.TERRAIN))
        g = idx[ground]
        if len(g):
            tex = np.sin(p[ground, :2] @ self._TEX_K.T + self._TEX_PH).mean(axis=1)
            refl[g] = np.clip(refl[g] * (1.0 + 0.25 * tex), 0.02, 1.0)
        fac = material[idx] == FACADE
        f = idx[fac]
        if len(f):
            n = normal[f].astype(np.float64)
            pf = p[fac]
            nh = np.hypot(n[:, 0], n[:, 1])
            wall = nh > 0.9
            along = (-n[:, 1] * pf[:, 0] + n[:, 0] * pf[:, 1]) / np.maximum(nh, 1e-6)
            fa = np.mod(along / 3.2, 1.0)
            fz = np.mod((pf[:, 2] + 0.6) / 3.1, 1.0)
            window = wall & (fa > 0.2) & (fa < 0.7) & (fz > 0.3) & (fz < 0.85)
            material[f] = np.where(window, GLASS, OPAQUE)
            refl[f] = np.clip(refl[f] * (1.0 + 0.15 * np.sin(1.7 * along + 2.3 * pf[:, 2])), 0.02, 1.0)

    def _cast_vehicles(self, o, d, times, dist, normal, refl, label, dynamic, material) -> None:
        t0, t1 = float(times.min()), float(times.max())
        t_mid, t_half = 0.5 * (t0 + t1), 0.5 * (t1 - t0)
        lo_o, hi_o = o.min(axis=0), o.max(axis=0)
        o_mean = 0.5 * (lo_o + hi_o)
        spread = 0.5 * float(np.hypot(*(hi_o[:2] - lo_o[:2])))
        # Over one cast (a sweep: 0.1 s) each vehicle's position and heading are interpolated
        # linearly between its poses at t_mid - dt, t_mid, t_mid + dt (exact on straights,
        # millimetres on curves).
        dt = max(t_half, 1e-3)
        Pa, Pm, Pb = (self.vehicle_poses(t) for t in (t_mid - dt, t_mid, t_mid + dt))
        centre = Pm[:, :3, 3] - self.origin
        rel = centre[:, :2] - o_mean[:2]
        dist_c = np.linalg.norm(rel, axis=1)
        motion = np.abs(self.vehicles["velocity"]) * t_half
        reach = self._veh_radius + motion + spread
        near = dist_c - reach < 130.0
        # hide vehicles overlapping the ego car (a revisit of the road in the other direction)
        ego = self.trajectory.interpolate(np.array([t_mid]))[0]
        loc = (centre - (ego[:3, 3] - self.origin)) @ ego[:3, :3]
        clash = (np.abs(loc[:, 0]) < 0.5 * self.vehicles["length"] + 4.5) & (np.abs(loc[:, 1]) < 0.5 * self.vehicles["width"] + 1.5) & (np.abs(loc[:, 2]) < 4.0)
        cand = np.flatnonzero(near & ~clash)
        if len(cand) == 0:
            return
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        az = np.arctan2(dy, dx)
        order = np.argsort(az, kind="stable")
        az_sorted = az[order]
        box_owner = self._veh_box["owner"]
        everything = np.arange(len(o))
        for v in cand:
            R = reach[v] + 0.3
            # azimuth window: the corners of the footprint grown by the motion and the spread
            # of the ray origins, seen from the mean origin
            fx, fy = Pm[v, 0, 0], Pm[v, 1, 0]
            hl = 0.5 * self.vehicles["length"][v] + motion[v] + spread + 0.3
            hw = 0.5 * self.vehicles["width"][v] + spread + 0.3
            lx = rel[v, 0] * fx + rel[v, 1] * fy
            ly = -rel[v, 0] * fy + rel[v, 1] * fx
            if abs(lx) <= hl and abs(ly) <= hw:
                rays = everything
            else:
                a0 = math.atan2(rel[v, 1], rel[v, 0])
                sx = np.array([hl, hl, -hl, -hl])
                sy = np.array([hw, -hw, hw, -hw])
                cx = rel[v, 0] + sx * fx - sy * fy
                cy = rel[v, 1] + sx * fy + sy * fx
                da = np.mod(np.arctan2(cy, cx) - a0 + np.pi, 2 * np.pi) - np.pi
                lo, hi = a0 + float(da.min()), a0 + float(da.max())
                parts = []
                for a, b in ((lo, hi), (lo - 2 * np.pi, hi - 2 * np.pi), (lo + 2 * np.pi, hi + 2 * np.pi)):
                    i0, i1 = np.searchsorted(az_sorted, [a, b])
                    if i1 > i0:
                        parts.append(order[i0:i1])
                if not parts:
                    continue
                rays = np.concatenate(parts) if len(parts) > 1 else parts[0]
            # rays passing within R of the vehicle (2D), ahead, in its elevation band, not
            # stopped by a static surface before reaching it
            wx = centre[v, 0] - o[rays, 0]
            wy = centre[v, 1] - o[rays, 1]
            rdx, rdy = dx[rays], dy[rays]
            cross = wx * rdy - wy * rdx
            along = wx * rdx + wy * rdy
            h2 = rdx * rdx + rdy * rdy
            dmin = max(dist_c[v] - R, 0.0)
            dzv = centre[v, 2] - o_mean[2]
            top = math.atan2(dzv + 5.0 + spread, max(dmin, 0.5))
            bottom = math.atan2(dzv - 1.0 - spread, max(dmin, 0.5) if dzv - 1.0 - spread < 0 else dist_c[v] + R)
            rdz = dz[rays]
            keep = (cross * cross <= R * R * h2) & (along > -R) & (rdz <= math.sin(top)) & (rdz >= math.sin(bottom)) & (dist[rays] > dmin)
            rays = rays[keep]
            if len(rays) == 0:
                continue
            f = ((times[rays] - t_mid) / dt)[:, None]
            pa, pm, pb = Pa[v, :3, 3], Pm[v, :3, 3], Pb[v, :3, 3]
            p = np.where(f < 0, pm + f * (pm - pa), pm + f * (pb - pm)) - self.origin
            ha, hm, hb = Pa[v, :2, 0], Pm[v, :2, 0], Pb[v, :2, 0]
            head = np.where(f < 0, hm + f * (hm - ha), hm + f * (hb - hm))
            head /= np.linalg.norm(head, axis=1, keepdims=True)
            cx_, cy_ = head[:, 0], head[:, 1]  # forward (cx, cy), left (-cy, cx)
            q = o[rays] - p
            ol = (q[:, 0] * cx_ + q[:, 1] * cy_, -q[:, 0] * cy_ + q[:, 1] * cx_, q[:, 2])
            rdx, rdy, rdz = dx[rays], dy[rays], dz[rays]
            dl = (rdx * cx_ + rdy * cy_, -rdx * cy_ + rdy * cx_, rdz)
            with np.errstate(divide="ignore"):
                inv = [1.0 / c for c in dl]
            best = dist[rays].astype(np.float64)
            best_axis = np.zeros(len(rays), dtype=np.int64)
            best_b = np.full(len(rays), -1)
            for b in np.flatnonzero(box_owner == v):
                c, h = self._veh_box["centre"][b], self._veh_box["half"][b]
                t_near = np.full(len(rays), -np.inf)
                t_far = np.full(len(rays), np.inf)
                axis = np.zeros(len(rays), dtype=np.int64)
                with np.errstate(invalid="ignore"):
                    for k in range(3):
                        ta = (c[k] - h[k] - ol[k]) * inv[k]
                        tb = (c[k] + h[k] - ol[k]) * inv[k]
                        lo_k, hi_k = np.fmin(ta, tb), np.fmax(ta, tb)
                        axis = np.where(lo_k > t_near, k, axis)
                        t_near = np.fmax(t_near, lo_k)
                        t_far = np.fmin(t_far, hi_k)
                ok = (t_near <= t_far) & (t_near > 0.0) & (t_near < best)
                if not ok.any():
                    continue
                best = np.where(ok, t_near, best)
                best_axis = np.where(ok, axis, best_axis)
                best_b = np.where(ok, b, best_b)
            won = np.flatnonzero(best_b >= 0)
            if len(won) == 0:
                continue
            r = rays[won]
            ax = best_axis[won]
            sgn = -np.sign(np.choose(ax, [dl[0][won], dl[1][won], dl[2][won]]))
            cw, sw = cx_[won], cy_[won]
            nrm = np.zeros((len(won), 3))
            nrm[:, 0] = np.where(ax == 0, cw, np.where(ax == 1, -sw, 0.0))
            nrm[:, 1] = np.where(ax == 0, sw, np.where(ax == 1, cw, 0.0))
            nrm[:, 2] = np.where(ax == 2, 1.0, 0.0)
            dist[r] = best[won].astype(np.float32)
            normal[r] = (sgn[:, None] * nrm).astype(np.float32)
            refl[r] = self._veh_box["refl"][best_b[won]]
            label[r] = Label.VEHICLE
            material[r] = self._veh_box["material"][best_b[won]]
            dynamic[r] = True

    # ------------------------------------------------------------------------- info
