"""Ground-truth trajectories for the drive simulator: presets and the real KITTI ones.

A :class:`Trajectory` holds LiDAR poses (world <- LiDAR, 4x4 float64, x forward, y left, z up)
at increasing stamps, and interpolates them at any time (SLERP rotation, C1 cubic Hermite /
Catmull-Rom translation), which is what the rolling sweep of :mod:`.sensor` needs: every azimuth
column is fired from the pose at its own time.

* :func:`preset` makes a synthetic drive: ``straight``, ``turns``, ``loop`` (returns to its
  start, same heading), ``figure-eight`` (closed, crosses itself), ``stop-and-go`` (full stops,
  zero-speed frames) and ``corridor`` (a long straight for the tunnel scene). Speeds stay in
  0-15 m/s, lateral acceleration under 2.5 m/s^2, longitudinal within +-3 m/s^2, with a gentle
  road grade (pitch) and no roll. Frame 0 is at the origin, heading +x.
* :func:`kitti` reads the real KITTI odometry ground truth shipped in
  ``inaf_batch/data/kitti_gt_poses`` (sequences 00-10, left-camera frame) and converts it to the
  LiDAR frame, ``L_i = inv(Tr) @ C_i @ Tr``, with ``Tr`` (velodyne -> camera) of ``calib_00.txt``
  (:data:`KITTI_TR`; the writers go back with ``Tr @ L @ inv(Tr)``). Stamps are 0.1 s apart
  (``times_00.txt`` for 00); a slice keeps the frame numbers and stamps of the source and is
  not re-based (its first pose is the source's pose of that frame).
* :func:`parse` turns a CLI-style spec (``"kitti:07"``, ``"loop"``) plus a frame range into one,
  at a scan rate (10 Hz by default; a 20 Hz drive has its scans 0.05 s apart: presets are made at
  that period, KITTI's 10 Hz ground truth is resampled and its frames count the resampled scans).
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from inaf_batch.geometry import se3

__all__ = [
    "DEFAULT_PRESET_FRAMES",
    "KITTI_SEQUENCES",
    "KITTI_TR",
    "NATIVE_RATE_HZ",
    "PRESETS",
    "Trajectory",
    "kitti",
    "parse",
    "preset",
]

PRESETS = ("straight", "turns", "loop", "figure-eight", "stop-and-go", "corridor")
KITTI_SEQUENCES = tuple(f"{i:02d}" for i in range(11))
DEFAULT_PRESET_FRAMES = 1000  # a preset spec with an open frame range gets this many frames
NATIVE_RATE_HZ = 10.0  # KITTI's scan rate, and the presets' default

_DATA = Path(__file__).resolve().parent.parent / "data" / "kitti_gt_poses"

# Motion limits of the presets (m/s, m/s^2).
_V_MAX = 15.0
_A_LAT = 2.5
_A_ACC = 1.5
_A_DEC = 2.5


# --------------------------------------------------------------------------------- Trajectory
@dataclass(frozen=True, eq=False)
class Trajectory:
    """LiDAR poses at stamps; ``frames`` are the source frame numbers (default 0..N-1)."""

    stamps: np.ndarray  # (N,) float64 s, strictly increasing
    poses: np.ndarray  # (N, 4, 4) float64, world <- LiDAR
    name: str
    frames: np.ndarray = field(default=None)  # type: ignore[assignment]  # (N,) int64

    def __post_init__(self) -> None:
        stamps = np.ascontiguousarray(self.stamps, dtype=np.float64)
        poses = np.ascontiguousarray(self.poses, dtype=np.float64)
        if stamps.ndim != 1 or len(stamps) == 0:
            raise ValueError(f"stamps must be a non-empty (N,) array, got shape {stamps.shape}")
        if poses.shape != (len(stamps), 4, 4):
            raise ValueError(f"poses must be ({len(stamps)}, 4, 4), got {poses.shape}")
        if len(stamps) > 1 and not np.all(np.diff(stamps) > 0.0):
            raise ValueError("stamps must be strictly increasing")
        frames = np.arange(len(stamps)) if self.frames is None else self.frames
        frames = np.ascontiguousarray(frames, dtype=np.int64)
        if frames.shape != stamps.shape:
            raise ValueError(f"frames must be ({len(stamps)},), got {frames.shape}")
        for name, value in (("stamps", stamps), ("poses", poses), ("frames", frames)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.stamps)

    def __getitem__(self, index: slice) -> "Trajectory":
        """A slice by position (not frame number), keeping frame numbers and stamps."""
        if not isinstance(index, slice):
            raise TypeError("Trajectory supports slicing only; use .poses[i] for one pose")
        return Trajectory(self.stamps[index], self.poses[index], self.name, self.frames[index])

    @property
    def duration(self) -> float:
        return float(self.stamps[-1] - self.stamps[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def path_length(self) -> float:
        """Sum of the straight distances between consecutive poses, m."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def speeds(self) -> np.ndarray:
        """(N-1,) mean speed between consecutive frames, m/s."""
        return np.linalg.norm(np.diff(self.positions, axis=0), axis=1) / np.diff(self.stamps)

    @functools.cached_property
    def _segment_logs(self) -> np.ndarray:
        """(N-1, 3) rotation vectors of ``R_i^T R_{i+1}`` (SLERP's per-segment rotation)."""
        R = self.poses[:, :3, :3]
        return se3.so3_log(np.swapaxes(R[:-1], -1, -2) @ R[1:])

    @functools.cached_property
    def _tangents(self) -> np.ndarray:
        """(N, 3) translation tangents (m/s): central differences inside, one-sided at the ends."""
        p, t = self.positions, self.stamps
        m = np.empty_like(p)
        m[1:-1] = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]
        m[0] = (p[1] - p[0]) / (t[1] - t[0])
        m[-1] = (p[-1] - p[-2]) / (t[-1] - t[-2])
        return m

    def interpolate(self, times: np.ndarray) -> np.ndarray:
        """Poses ``times.shape + (4, 4)`` at arbitrary times, vectorised.

        Rotation: SLERP between the two neighbouring poses (``R_i exp(u log(R_i^T R_i+1))``).
        Translation: cubic Hermite with Catmull-Rom (central-difference) tangents, C1. Outside
        ``[stamps[0], stamps[-1]]`` the first/last segment's motion is extrapolated at constant
        velocity (translation along the end tangent, rotation along the end segment's
        geodesic), so a sweep starting before the first stamp is well defined. At the stamps
        themselves the stored poses come back exactly.
        """
        t = np.asarray(times, dtype=np.float64)
        shape = t.shape
        t = t.reshape(-1)
        n = len(self.stamps)
        out = np.zeros((len(t), 4, 4))
        out[:, 3, 3] = 1.0
        if n == 1:
            out[:] = self.poses[0]
            return out.reshape(shape + (4, 4))
        s = self.stamps
        i = np.clip(np.searchsorted(s, t, side="right") - 1, 0, n - 2)
        h = s[i + 1] - s[i]
        u = (t - s[i]) / h
        # rotation
        R = self.poses[:, :3, :3]
        out[:, :3, :3] = R[i] @ se3.so3_exp(u[:, None] * self._segment_logs[i])
        # translation
        p, m = self.positions, self._tangents
        u2, u3 = u * u, u * u * u
        h00 = 2.0 * u3 - 3.0 * u2 + 1.0
        h10 = u3 - 2.0 * u2 + u
        h01 = -2.0 * u3 + 3.0 * u2
        h11 = u3 - u2
        trans = (
            h00[:, None] * p[i]
            + (h10 * h)[:, None] * m[i]
            + h01[:, None] * p[i + 1]
            + (h11 * h)[:, None] * m[i + 1]
        )
        before, after = t < s[0], t > s[-1]
        if np.any(before):
            trans[before] = p[0] + (t[before] - s[0])[:, None] * m[0]
        if np.any(after):
            trans[after] = p[-1] + (t[after] - s[-1])[:, None] * m[-1]
        out[:, :3, 3] = trans
        exact = t == s[i + 1]  # (the last stamp: the stored pose, not R_i exp(log(...)))
        if np.any(exact):
            out[exact] = self.poses[i[exact] + 1]
        return out.reshape(shape + (4, 4))


# ---------------------------------------------------------------------------------- KITTI
def _read_tr() -> np.ndarray:
    for line in (_DATA / "calib_00.txt").read_text().splitlines():
        if line.startswith("Tr:"):
            values = np.array([float(x) for x in line.split()[1:13]])
            Tr = np.eye(4)
            Tr[:3, :] = values.reshape(3, 4)
            return Tr
    raise ValueError(f"no 'Tr:' line in {_DATA / 'calib_00.txt'}")


KITTI_TR: np.ndarray = _read_tr()
KITTI_TR.setflags(write=False)
_KITTI_TR_INV = np.linalg.inv(KITTI_TR)


@functools.lru_cache(maxsize=16)
def _kitti_full(sequence: str) -> tuple[np.ndarray, np.ndarray]:
    path = _DATA / f"{sequence}.txt"
    if not path.is_file():
        raise ValueError(f"{path}: no KITTI ground truth for sequence {sequence!r} (00..10)")
    C = se3.kitti_lines_to_poses(np.loadtxt(path, dtype=np.float64, ndmin=2))
    L = _KITTI_TR_INV @ C @ KITTI_TR
    times_path = _DATA / f"times_{sequence}.txt"
    if times_path.is_file():
        stamps = np.loadtxt(times_path, dtype=np.float64).reshape(-1)
        if len(stamps) != len(L):
            raise ValueError(f"{times_path}: {len(stamps)} stamps for {len(L)} poses")
    else:
        stamps = 0.1 * np.arange(len(L))
    L.setflags(write=False)
    stamps.setflags(write=False)
    return stamps, L


def _sequence_name(sequence: str | int) -> str:
    s = str(sequence).strip()
    if not s.isdigit():
        raise ValueError(f"KITTI sequence must be a number 00..10, got {sequence!r}")
    return f"{int(s):02d}"


def kitti(sequence: str | int, start: int = 0, stop: int | None = None, rate_hz: float = NATIVE_RATE_HZ) -> Trajectory:
    """The real KITTI ground truth of ``sequence`` (00..10), frames ``start..stop-1``, LiDAR frame.
    At another ``rate_hz`` than KITTI's 10 Hz the whole sequence is first resampled every
    ``1 / rate_hz`` s from its first stamp (:meth:`Trajectory.interpolate`), frames renumbered."""
    seq = _sequence_name(sequence)
    stamps, L = _kitti_full(seq)
    if rate_hz != NATIVE_RATE_HZ:
        stamps, L = _resampled(stamps, L, rate_hz)
    n = len(L)
    stop = n if stop is None else min(int(stop), n)
    start = int(start)
    if start < 0 or start >= stop:
        raise ValueError(f"kitti:{seq} has frames 0..{n - 1}; empty range {start}:{stop}")
    return Trajectory(stamps[start:stop], L[start:stop], f"kitti:{seq}", np.arange(start, stop))


def _resampled(stamps: np.ndarray, poses: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    count = int(np.floor((stamps[-1] - stamps[0]) * rate_hz + 1e-9)) + 1
    resampled = stamps[0] + np.arange(count) / rate_hz
    return resampled, Trajectory(stamps, poses, "kitti").interpolate(resampled)


# -------------------------------------------------------------------------------- presets
def _rng(name: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _random_wave(rng: np.random.Generator, x: np.ndarray, amplitude: float, wavelengths: tuple[float, float], n: int = 4) -> np.ndarray:
    """Sum of ``n`` random sines with the given wavelength range; peak amplitude <= ``amplitude``."""
    lam = rng.uniform(wavelengths[0], wavelengths[1], n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    weight = rng.uniform(0.5, 1.0, n)
    weight *= amplitude / weight.sum()
    return (weight[:, None] * np.sin(2.0 * np.pi * x[None, :] / lam[:, None] + phase[:, None])).sum(0)


def _integrate_heading(kappa: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading and x, y of a path with curvature ``kappa`` sampled every ``ds`` (trapezoid)."""
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    c, s = np.cos(yaw), np.sin(yaw)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * ds)])
    y = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * ds)])
    return yaw, x, y


def _speed_profile(kappa: np.ndarray, ds: float, v_cruise: np.ndarray, v_start: float, v_end: float | None = None) -> np.ndarray:
    """Speed along the path: cruise, capped by lateral acceleration, accel/decel limited."""
    v = np.minimum(v_cruise, np.sqrt(_A_LAT / np.maximum(np.abs(kappa), 1e-9)))
    v = np.minimum(v, _V_MAX)
    v[0] = min(v[0], v_start)
    for k in range(1, len(v)):
        v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + 2.0 * _A_ACC * ds))
    if v_end is not None:
        v[-1] = min(v[-1], v_end)
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2.0 * _A_DEC * ds))
    return v


def _curvature_blocks(blocks: list[tuple[float, float, float]], ds: float) -> np.ndarray:
    """Curvature samples from (length, kappa_start, kappa_end) blocks (linear inside a block)."""
    parts = []
    for length, k0, k1 in blocks:
        n = max(int(round(length / ds)), 1)
        parts.append(np.linspace(k0, k1, n, endpoint=False))
    return np.concatenate(parts)


def _turn(angle: float, radius: float, ramp: float) -> list[tuple[float, float, float]]:
    """A turn of ``angle`` rad (signed) at ``radius`` with clothoid ramps of length ``ramp``."""
    k = math.copysign(1.0 / radius, angle)
    arc = abs(angle) * radius - ramp  # the two ramps turn as much as one ramp-length of arc
    if arc < 0.0:
        ramp, arc = abs(angle) * radius, 0.0
    return [(ramp, 0.0, k), (arc, k, k), (ramp, k, 0.0)]


def _closed_shape(name: str, rng: np.random.Generator, ds: float) -> tuple[np.ndarray, float]:
    """Curvature of a closed unit-scale shape (perimeter ~1) and its exact total turning."""
    if name == "loop":
        aspect = rng.uniform(1.0, 2.2)
        corner = rng.uniform(0.06, 0.1)  # corner radius / long side
        a, b = 1.0, 1.0 / aspect
        r = corner * a
        blocks = [(0.5 * (a - 2 * r), 0.0, 0.0)]
        for side in (b, a, b):
            blocks += _turn(0.5 * np.pi, r, 0.4 * r) + [(side - 2 * r, 0.0, 0.0)]
        blocks += _turn(0.5 * np.pi, r, 0.4 * r) + [(0.5 * (a - 2 * r), 0.0, 0.0)]
        total = 2.0 * np.pi
    else:  # figure-eight: two circles joined by straights crossing at the start
        alpha = np.radians(rng.uniform(28.0, 40.0))
        r = 1.0
        straight = r / math.tan(alpha)
        lobe = np.pi + 2.0 * alpha
        blocks = [(straight, 0.0, 0.0)] + _turn(-lobe, r, 0.3 * r) + [(2 * straight, 0.0, 0.0)]
        blocks += _turn(lobe, r, 0.3 * r) + [(straight, 0.0, 0.0)]
        total = 0.0
    length = sum(bl[0] for bl in blocks)
    kappa = _curvature_blocks([(bl[0] / length, bl[1] * length, bl[2] * length) for bl in blocks], ds)
    return kappa, total


def _poses_from_path(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, z: np.ndarray, dz: np.ndarray) -> np.ndarray:
    pitch = -np.arctan(dz)
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    T = np.zeros((len(x), 4, 4))
    # Rz(yaw) @ Ry(pitch)
    T[:, 0, 0], T[:, 0, 1], T[:, 0, 2] = cy * cp, -sy, cy * sp
    T[:, 1, 0], T[:, 1, 1], T[:, 1, 2] = sy * cp, cy, sy * sp
    T[:, 2, 0], T[:, 2, 1], T[:, 2, 2] = -sp, 0.0, cp
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = x, y, z
    T[:, 3, 3] = 1.0
    return T


def _sample_path(s_frames: np.ndarray, s_grid: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, elevation) -> np.ndarray:
    xf = np.interp(s_frames, s_grid, x)
    yf = np.interp(s_frames, s_grid, y)
    yawf = np.interp(s_frames, s_grid, yaw)
    z, dz = elevation(s_frames)
    return _poses_from_path(xf, yf, yawf, z - elevation(np.zeros(1))[0][0], dz)


def _elevation_fn(rng: np.random.Generator, amplitude: float, wavelengths, period_len: float | None = None):
    n = 3
    if period_len is None:
        lam = rng.uniform(wavelengths[0], wavelengths[1], n)
    else:  # periodic over a closed path
        lam = period_len / rng.integers(1, 4, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, n)
    weight = rng.uniform(0.5, 1.0, n)
    # keep the grade under ~3 %
    grade = (weight * 2.0 * np.pi / lam).sum()
    scale = min(amplitude / weight.sum(), 0.03 / max(grade, 1e-12))
    weight = weight * scale

    def f(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        arg = 2.0 * np.pi * s[None, :] / lam[:, None] + phase[:, None]
        z = (weight[:, None] * np.sin(arg)).sum(0)
        dz = (weight[:, None] * (2.0 * np.pi / lam[:, None]) * np.cos(arg)).sum(0)
        return z, dz

    return f


def _time_along(v: np.ndarray, ds: float) -> np.ndarray:
    """Cumulative time at each path sample for speeds ``v`` (all > 0 except possibly ends)."""
    vm = np.maximum(0.5 * (v[1:] + v[:-1]), 1e-3)
    return np.concatenate([[0.0], np.cumsum(ds / vm)])


def preset(name: str, frames: int, seed: int = 0, period: float = 0.1) -> Trajectory:
    """A synthetic drive of ``frames`` frames ``period`` s apart (see the module docstring)."""
    if name not in PRESETS:
        raise ValueError(f"unknown trajectory preset {name!r}; expected one of {', '.join(PRESETS)}")
    frames = int(frames)
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if not period > 0.0:
        raise ValueError(f"period must be > 0, got {period}")
    rng = _rng(name, seed)
    stamps = period * np.arange(frames)
    T = float(stamps[-1])
    ds = 0.25

    if name in ("loop", "figure-eight"):
        kappa_unit, total = _closed_shape(name, rng, 1e-3)
        v_cruise = rng.uniform(8.0, 11.0)

        def lap_time(P: float) -> tuple[float, np.ndarray, np.ndarray]:
            n = max(int(P / ds), 8)
            sg = np.linspace(0.0, P, n + 1)
            kap = np.interp(sg / P, np.linspace(0.0, 1.0, len(kappa_unit)), kappa_unit) / P
            v0 = min(v_cruise, math.sqrt(_A_LAT / max(abs(kap[0]), 1e-9)))
            v = _speed_profile(kap, P / n, np.full(len(sg), v_cruise), v0, v0)
            return _time_along(v, P / n)[-1], sg, kap

        lo, hi = 1.0, max(2.0, _V_MAX * T + 10.0)
        for _ in range(60):  # lap time grows with the perimeter: bisection
            mid = 0.5 * (lo + hi)
            if lap_time(mid)[0] < T:
                lo = mid
            else:
                hi = mid
        P = 0.5 * (lo + hi)
        _, sg, kap = lap_time(P)
        dsg = sg[1] - sg[0]
        yaw, x, y = _integrate_heading(kap, dsg)
        f = sg / P  # close exactly: remove the (tiny) integration drift linearly
        yaw = yaw - f * (yaw[-1] - total)
        c, s = np.cos(yaw), np.sin(yaw)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * dsg)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * dsg)])
        x, y = x - f * x[-1], y - f * y[-1]
        v0 = min(v_cruise, math.sqrt(_A_LAT / max(abs(kap[0]), 1e-9)))
        v = _speed_profile(kap, dsg, np.full(len(sg), v_cruise), v0, v0)
        tg = _time_along(v, dsg)
        tg *= T / tg[-1] if tg[-1] > 0 else 1.0
        s_frames = np.interp(stamps, tg, sg)
        s_frames[-1] = P
        # periodic along the lap (a figure-eight: over each half, so it crosses at one height)
        elev = _elevation_fn(rng, rng.uniform(0.3, 1.5), (100.0, 400.0), period_len=P if name == "loop" else 0.5 * P)
        poses = _sample_path(s_frames, sg, x, y, yaw, elev)
        poses[-1] = poses[0]  # the loop closes exactly
        return Trajectory(stamps, poses, name)

    length = _V_MAX * T + 60.0
    n = int(length / ds) + 2
    sg = ds * np.arange(n)
    if name == "turns":
        blocks: list[tuple[float, float, float]] = [(rng.uniform(20.0, 50.0), 0.0, 0.0)]
        total = blocks[0][0]
        while total < length:
            if rng.random() < 0.65:
                angle = math.copysign(0.5 * np.pi, rng.uniform(-1, 1)) * rng.uniform(0.9, 1.0)
                radius = rng.uniform(10.0, 25.0)
            else:
                angle = rng.uniform(-1, 1) * np.radians(rng.uniform(20.0, 60.0))
                radius = rng.uniform(30.0, 80.0)
            turn = _turn(angle, radius, 0.3 * radius)
            straight = (rng.uniform(30.0, 110.0), 0.0, 0.0)
            blocks += turn + [straight]
            total += sum(b[0] for b in turn) + straight[0]
        kappa = _curvature_blocks(blocks, ds)[:n]
        if len(kappa) < n:
            kappa = np.concatenate([kappa, np.zeros(n - len(kappa))])
    else:
        wobble = {"straight": 2e-4, "corridor": 5e-5, "stop-and-go": 2e-3}[name]
        kappa = _random_wave(rng, sg, wobble, (150.0, 600.0))
    yaw, x, y = _integrate_heading(kappa, ds)

    if name == "stop-and-go":
        # speed as a function of time: go (smooth ramp up, cruise), stop (smooth ramp down, hold)
        dt = 0.01
        tt = np.arange(0.0, T + dt, dt)
        v = np.zeros_like(tt)
        t0 = rng.uniform(0.5, 1.5)  # starts standing
        while t0 < T:
            vc = rng.uniform(6.0, 12.0)
            up = vc / rng.uniform(1.0, 1.4) * 1.5  # smoothstep peak accel = 1.5 * mean
            cruise = rng.uniform(2.0, 8.0)
            down = vc / rng.uniform(1.5, 1.9) * 1.5
            hold = rng.uniform(1.5, 4.0)
            a, b, c_, d = t0, t0 + up, t0 + up + cruise, t0 + up + cruise + down
            seg = (tt >= a) & (tt < d)
            v[seg] = vc * np.where(tt[seg] < b, _smoothstep((tt[seg] - a) / up),
                                   np.where(tt[seg] < c_, 1.0, 1.0 - _smoothstep((tt[seg] - c_) / down)))
            t0 = d + hold
        s_t = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
        s_frames = np.interp(stamps, tt, s_t)
        # the integrator leaves exact plateaus while standing: zero-speed frames are exact
    else:
        if name == "corridor":
            v_cruise = np.full(n, rng.uniform(10.0, 13.0)) + _random_wave(rng, sg, 0.5, (200.0, 500.0))
            v0 = v_cruise[0]
        elif name == "straight":
            v_cruise = np.full(n, rng.uniform(10.0, 13.0)) + _random_wave(rng, sg, 1.0, (100.0, 300.0))
            v0 = rng.uniform(5.0, 8.0)
        else:
            v_cruise = np.full(n, rng.uniform(9.0, 12.0)) + _random_wave(rng, sg, 0.8, (100.0, 300.0))
            v0 = rng.uniform(5.0, 8.0)
        v = _speed_profile(kappa, ds, np.minimum(v_cruise, _V_MAX - 0.5), v0)
        tg = _time_along(v, ds)
        s_frames = np.interp(stamps, tg, sg)
    elev = _elevation_fn(rng, rng.uniform(0.3, 1.5), (150.0, 500.0))
    poses = _sample_path(s_frames, sg, x, y, yaw, elev)
    return Trajectory(stamps, poses, name)


# ----------------------------------------------------------------------------------- parse
def parse(spec: str, frames: tuple[int, int | None] = (0, None), seed: int = 0, rate_hz: float = NATIVE_RATE_HZ) -> Trajectory:
    """``"kitti:NN"`` (real ground truth) or a preset name, frames ``start..stop-1``, scans
    ``1 / rate_hz`` s apart.

    A preset is generated with ``stop`` frames (``DEFAULT_PRESET_FRAMES`` when open) and sliced,
    so its frame numbers and stamps match those of the whole preset drive.
    """
    start, stop = frames
    start = int(start)
    spec = spec.strip()
    if spec.lower().startswith("kitti:"):
        return kitti(spec.split(":", 1)[1], start, stop, rate_hz)
    if spec not in PRESETS:
        raise ValueError(f"unknown trajectory {spec!r}: expected 'kitti:00'..'kitti:10' or one of {', '.join(PRESETS)}")
    total = DEFAULT_PRESET_FRAMES if stop is None else int(stop)
    if start < 0 or start >= total:
        raise ValueError(f"empty frame range {start}:{total} for preset {spec!r}")
    return preset(spec, total, seed, period=1.0 / rate_hz)[start:total]
