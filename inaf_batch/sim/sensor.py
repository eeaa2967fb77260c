"""A Velodyne HDL-64E model with a rolling sweep, as mounted on the KITTI car.

Geometry
--------
64 beams at the HDL-64E's non-uniform elevations (:data:`HDL64_ELEVATIONS_DEG`: an upper block
of 32 lasers from +2.0 to -8.33 deg, ~1/3 deg apart, and a lower block of 32 from -8.87 to
-24.87 deg, ~1/2 deg apart, each with its small calibration irregularity), ``azimuth_steps``
columns per turn, ``rate_hz`` turns a second.

**Ring order**: ring ``i`` is the beam at ``elevations_deg[i]``; with the default table ring 0
is the TOP beam (+2.0 deg) and ring 63 the bottom one, as KITTI stores its scans (ring-major,
top first). Points come out ring-major, each ring in firing order. A point is
``(0, 0, emitter_height) + range * (cos(el) cos(phi), cos(el) sin(phi), sin(el))``.

**Sweep phase**: the stamp is the moment the head faces forward (+x), as KITTI's camera
trigger. Column ``k`` (0..N-1) fires at ``tau_k = -0.5/rate + k/(N*rate)`` relative to the stamp
(-0.05 s .. +0.05 s at 10 Hz) at azimuth ``phi_k = pi - 2 pi k / N`` in the LiDAR frame: the
head turns clockwise seen from above (the Velodyne direction; ``clockwise=False`` reverses it),
starting and ending behind the car (the seam at 180 deg), passing the left side first, facing
+x at ``tau = 0`` (column N/2), then the right side. This is the convention of KISS-ICP's KITTI
timestamps (``t = 0.5 (-atan2(y, x)/pi + 1)``).

**Rolling sweep**: column k is cast from the sensor pose interpolated at ``stamp + tau_k (1 + e)``
(:meth:`Trajectory.interpolate`; ``e`` the turn's own period error, below), the moving vehicles are
where they are at that time, and each point is expressed in the LiDAR frame of its own capture time
(the raw sweep, as a driver publishes it); ``SimScan.point_time`` keeps the nominal ``tau``. To undo
the sweep: ``world = T(stamp + tau) @ p`` (:meth:`SimulatedDrive.motion_compensated`, which the
KITTI writer gets: KITTI odometry's scans are motion-compensated).

Returns
-------
* range: the true distance plus Gaussian noise, ``sqrt(range_noise_m^2 + (0.5 * r *
  beam_divergence * tan(incidence))^2)`` (the footprint spreads on grazing surfaces; tan
  capped at 5);
* vegetation returns from inside the crown (an exponential depth of ``vegetation_depth_m``);
  fences let ``fence_pass`` of the rays through to whatever is behind; glass (car cabins, facade
  windows) gives no return for ``glass_loss`` of the rays, one from 0.3-3 m behind the pane for
  ``glass_behind``, a weak one otherwise;
* dropouts: random ``dropout``, and weak returns lost (detection probability logistic in
  ``log(strength)``, ``strength = albedo * (0.3 + 0.7 cos(incidence)) / r^2``, around
  ``detect_threshold``), so dark, far or grazing surfaces thin out; the KITTI car body and roof
  rack occlude the lowest beams at the front, the rear and a few narrow sectors
  (``ego_occlusion``, read off the real scans); ranges outside ``[min_range, max_range]`` are
  dropped;
* the lasers fire from ``emitter_height`` (0.12 m) above the LiDAR frame origin, the HDL-64E's
  vertical offset: it is what makes KITTI's apparent beam elevations run from about +2.4 to
  -23.5 deg at the ranges they hit rather than the nominal +2.0 to -24.9 deg;
* intensity (0..1, KITTI-like, mean ~0.28): ``gain_beam * albedo * (1 - lambert + lambert *
  cos(incidence)) * near(r) * far(r)``. ``lambert`` is only 0.25 because KITTI's ground
  intensity hardly changes from 4 m to 20 m although the incidence goes from 65 to 85 deg;
  ``far(r) = f + (1 - f) / (1 + (r / intensity_range_m)^power)`` and ``near(r)`` a smoothstep
  ramp (upper block 4.5-8.5 m, lower block 2.5-5 m: KITTI's close returns are dark), both fitted
  to the real scans; a fixed per-laser gain table; 8 % multiplicative and 0.015 additive noise;
  weak returns (``strength`` around ``zero_intensity_strength``) and values under
  ``intensity_floor`` read 0 (KITTI: ~9 % zeros, most of them far or very near); clipped to
  [0, 0.99] and quantised to 0.01 as KITTI's are.

Calibration and timing errors
-----------------------------
Real HDL-64E returns are not where the ideal geometry puts them. These errors are on by default, at
the sizes KITTI's scans show, fixed for the sensor (the same in every drive and seed) unless said:

* ``vertical_offset_deg`` (0.205): every beam fires that much *above* the elevation its return is
  computed with, so flat ground comes out as a shallow cone (3.6 mm lower per metre of range) and
  the scan slightly squashed. From the literature: KISS-ICP's ``correct_kitti_scan`` raises every
  KITTI point by 0.205 deg to undo just this (CT-ICP and IMLS-SLAM correct 0.205-0.22 deg); the ten
  real frames cannot pin it down (their ground is not flat enough: kerbs, camber, slope).
* ``laser_range_offset_m`` (0.016, 0.02): a per-laser range bias (what is left of the HDL-64E's
  per-laser ``distCorrection`` calibration), a part alternating in sign ring to ring plus a random
  part (1 sigma), from one fixed table. Read off the real frames: on walls, each ring's returns sit
  off the plane of the neighbouring rings by a ring-constant amount, the same in front and behind,
  near and far, left- and right-facing (so a range bias, not motion, azimuth or elevation): 42 mm
  rms over the rings, alternating (correlation of neighbouring rings -0.76). The same measure on
  this model's simulated KITTI 00 frames 1-10: 38-41 mm, -0.80..-0.83; without it, 2 mm.
* ``sweep_period_jitter`` (0.0017): each turn takes ``period * (1 + e)``, ``e`` drawn per scan, so
  the columns fire at ``stamp + tau_k (1 + e)`` while the point times stay the nominal ``tau_k``, as
  a driver reports them, and the KITTI export's motion compensation (which works from those times)
  is off by as much. KITTI 00's scan intervals, each one turn (the cameras fire as the head faces
  forward), are 103.65 ms +- 0.17 ms.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .layout import GLASS, Label

if TYPE_CHECKING:  # the sensor's config is read by light modules (the CLI's checks): no Open3D for it
    from .scene import Scene
    from .trajectory import Trajectory

__all__ = ["HDL64_ELEVATIONS_DEG", "Hdl64Config", "SimScan", "beam_directions", "column_times", "laser_range_offsets", "simulate_scan"]


def _hdl64_elevations() -> tuple[float, ...]:
    # Nominal blocks plus fixed small irregularities (a calibration file's worth of them).
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.87, -24.87, 32)
    jitter_u = np.array([0.00, 0.03, -0.02, 0.04, -0.03, 0.01, 0.02, -0.04, 0.03, -0.01, 0.02, -0.03, 0.04,
                         -0.02, 0.01, -0.04, 0.02, 0.03, -0.01, 0.04, -0.03, 0.02, -0.02, 0.01, 0.03, -0.04,
                         0.02, -0.01, 0.04, -0.02, 0.01, 0.00])
    jitter_l = np.array([0.00, -0.05, 0.04, -0.03, 0.06, -0.04, 0.02, 0.05, -0.06, 0.03, -0.02, 0.05, -0.04,
                         0.06, -0.03, 0.02, -0.05, 0.04, -0.02, 0.06, -0.05, 0.03, -0.04, 0.05, -0.03, 0.02,
                         -0.06, 0.04, -0.02, 0.05, -0.03, 0.00])
    return tuple(float(round(x, 3)) for x in np.concatenate([upper + jitter_u, lower + jitter_l]))


HDL64_ELEVATIONS_DEG: tuple[float, ...] = _hdl64_elevations()
_UPPER_BLOCK_BELOW = -8.6  # beams above this elevation belong to the upper block

# The KITTI car and its roof rack occlude the lowest beams: (nominal elevation below which,
# azimuth centre, half width), deg; read off the real scans' empty sectors.
_EGO_SECTORS = (
    (-20.8, 180.0, 21.0), (-22.8, 0.0, 11.0),
    (-22.8, -155.0, 5.0), (-22.8, -125.0, 4.0), (-22.8, -75.0, 4.0), (-22.8, -35.0, 4.0),
    (-22.8, 15.0, 4.0), (-22.8, 137.0, 6.0),
)


@dataclass(frozen=True)
class Hdl64Config:
    """The sensor model (see the module docstring for what each term does)."""

    elevations_deg: tuple[float, ...] = HDL64_ELEVATIONS_DEG  # ring 0 = top beam
    azimuth_steps: int = 2000
    rate_hz: float = 10.0
    max_range: float = 120.0
    min_range: float = 1.0
    range_noise_m: float = 0.02
    beam_divergence: float = 0.0015  # rad
    dropout: float = 0.01
    detect_threshold: float = 4e-5  # albedo-weighted return strength (1/m^2) at 50 % detection
    mount_height: float = 1.73  # LiDAR frame origin above the road, m (KITTI); the scene's road is laid there
    emitter_height: float = 0.12  # the lasers fire from (0, 0, emitter_height) in the LiDAR frame
    clockwise: bool = True
    ego_occlusion: bool = True
    vegetation_depth_m: float = 0.4
    fence_pass: float = 0.4
    glass_loss: float = 0.35  # share of window hits with no return
    glass_behind: float = 0.35  # ... with a return from 0.3-3 m behind the pane
    lambert: float = 0.25  # share of the cos(incidence) term in the intensity
    intensity_gain: float = 1.07
    intensity_range_m: float = 25.0  # far falloff: far + (1 - far) / (1 + (r / this)^power)
    intensity_range_power: float = 3.0
    intensity_far_level: float = 0.45
    intensity_near_upper_m: tuple[float, float] = (4.5, 8.5)  # near-range ramp 0 -> 1, upper block
    intensity_near_lower_m: tuple[float, float] = (2.5, 5.0)  # ... lower block
    intensity_floor: float = 0.035  # weaker intensities read 0
    zero_intensity_strength: float = 1e-4  # weak (detected) returns report 0 around this strength
    beam_gain_spread: float = 0.08  # per-laser intensity gain (fixed calibration table)
    # calibration and timing errors, at KITTI's sizes (module docstring); 0 switches each off
    vertical_offset_deg: float = 0.205  # the beams fire this much above the elevations the points are computed with
    laser_range_offset_m: tuple[float, float] = (0.016, 0.02)  # per-laser range bias, m: alternating, random (1 sigma)
    sweep_period_jitter: float = 0.0017  # 1-sigma relative error of each turn's period (point times stay nominal)

    def __post_init__(self) -> None:
        if len(self.elevations_deg) < 1:
            raise ValueError("elevations_deg must not be empty")
        if self.azimuth_steps < 4 or self.azimuth_steps % 2:
            raise ValueError(f"azimuth_steps must be even and >= 4, got {self.azimuth_steps}")
        if not self.rate_hz > 0 or not self.max_range > self.min_range >= 0:
            raise ValueError("need rate_hz > 0 and max_range > min_range >= 0")
        if not abs(self.vertical_offset_deg) <= 2.0:
            raise ValueError("vertical_offset_deg must lie within +-2 degrees (a calibration error, not a tilt)")
        if len(self.laser_range_offset_m) != 2 or min(self.laser_range_offset_m) < 0:
            raise ValueError("laser_range_offset_m must be two sizes >= 0: (alternating, random)")
        if not 0 <= self.sweep_period_jitter < 0.1:
            raise ValueError("sweep_period_jitter must lie in [0, 0.1)")

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True, eq=False)
class SimScan:
    """One simulated sweep. Points are in the LiDAR frame at each point's capture time."""

    frame: int  # source frame number
    stamp: float  # s, the trajectory's clock; the beam faces +x at this instant
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity (0..1)
    point_time: np.ndarray  # (N,) float32 s relative to stamp, in [-0.5/rate, 0.5/rate)
    ring: np.ndarray  # (N,) uint16, 0 = top beam
    pose: np.ndarray  # (4, 4) float64 ground-truth LiDAR pose at stamp (world <- LiDAR)
    label: np.ndarray = field(default=None)  # type: ignore[assignment]  # (N,) uint8 scene.Label
    dynamic: np.ndarray = field(default=None)  # type: ignore[assignment]  # (N,) bool: on a moving vehicle
    column: np.ndarray = field(default=None)  # type: ignore[assignment]  # (N,) uint16 firing column

    def __len__(self) -> int:
        return len(self.points)

    @property
    def xyz(self) -> np.ndarray:
        return self.points[:, :3]


def _beam_gains(beams: int, spread: float) -> np.ndarray:
    """A fixed per-laser gain table (the same for every drive and seed)."""
    g = 1.0 + spread * np.random.default_rng(6400).standard_normal(beams)
    return np.clip(g, 0.5, 1.5)


def laser_range_offsets(config: Hdl64Config) -> np.ndarray:
    """(B,) the fixed range bias of each laser, m (ring order; the same for every drive and seed)."""
    alternating, spread = config.laser_range_offset_m
    sign = np.where(np.arange(config.beams) % 2 == 0, 1.0, -1.0)
    return alternating * sign + spread * np.random.default_rng(6401).standard_normal(config.beams)


def column_times(config: Hdl64Config) -> np.ndarray:
    """(N,) firing time of each column relative to the stamp, s."""
    n = config.azimuth_steps
    return (-0.5 + np.arange(n) / n) / config.rate_hz


def beam_directions(config: Hdl64Config, fired: bool = False) -> np.ndarray:
    """(N, B, 3) unit directions in the LiDAR frame, per column and beam: those the points are
    computed with (the table), or with ``fired`` those the beams really take (the table raised by
    ``vertical_offset_deg``)."""
    n = config.azimuth_steps
    phi = np.pi - 2.0 * np.pi * np.arange(n) / n
    if not config.clockwise:
        phi = -phi
    el = np.radians(np.asarray(config.elevations_deg, dtype=np.float64) + (config.vertical_offset_deg if fired else 0.0))
    ce, se = np.cos(el), np.sin(el)
    d = np.empty((n, len(el), 3))
    d[..., 0] = np.cos(phi)[:, None] * ce[None, :]
    d[..., 1] = np.sin(phi)[:, None] * ce[None, :]
    d[..., 2] = se[None, :]
    return d


_DIR_CACHE: dict[tuple, np.ndarray] = {}


def _directions_cached(config: Hdl64Config, fired: bool = False) -> np.ndarray:
    key = (config.elevations_deg, config.azimuth_steps, config.clockwise, config.vertical_offset_deg if fired else 0.0)
    d = _DIR_CACHE.get(key)
    if d is None:
        d = beam_directions(config, fired)
        d.setflags(write=False)
        if len(_DIR_CACHE) > 8:
            _DIR_CACHE.clear()
        _DIR_CACHE[key] = d
    return d


def _ego_mask(config: Hdl64Config) -> np.ndarray:
    """(N, B) True where the KITTI car body blocks the beam."""
    n, b = config.azimuth_steps, config.beams
    if not config.ego_occlusion:
        return np.zeros((n, b), dtype=bool)
    phi = np.degrees(np.pi - 2.0 * np.pi * np.arange(n) / n)
    if not config.clockwise:
        phi = -phi
    el = np.asarray(config.elevations_deg)
    out = np.zeros((n, b), dtype=bool)
    for el_max, az_c, half in _EGO_SECTORS:
        dphi = np.abs((phi - az_c + 180.0) % 360.0 - 180.0)
        out |= (dphi[:, None] <= half) & (el[None, :] < el_max)
    return out


def simulate_scan(scene: Scene, trajectory: Trajectory, frame_index: int, config: Hdl64Config, rng: np.random.Generator) -> SimScan:
    """Simulate the sweep of ``trajectory`` frame ``frame_index`` (a position 0..N-1)."""
    i = int(frame_index)
    if not 0 <= i < len(trajectory):
        raise IndexError(f"frame_index {i} outside 0..{len(trajectory) - 1}")
    stamp = float(trajectory.stamps[i])
    n, b = config.azimuth_steps, config.beams
    tau = column_times(config)  # what the sensor reports
    # drawn whatever the jitter, so that switching it off leaves every other draw as it was
    fired_tau = tau * (1.0 + config.sweep_period_jitter * rng.standard_normal())
    T = trajectory.interpolate(stamp + fired_tau)  # (N, 4, 4) pose of each column
    d_loc = _directions_cached(config)  # (N, B, 3) the directions the points are computed with
    d_fired = _directions_cached(config, fired=True)
    blocked = _ego_mask(config)
    live = ~blocked.reshape(-1)
    d_world = np.matmul(d_fired, np.swapaxes(T[:, :3, :3], 1, 2)).reshape(-1, 3)
    emit = T[:, :3, 3] + config.emitter_height * T[:, :3, 2]
    origins = np.broadcast_to(emit[:, None, :], (n, b, 3)).reshape(-1, 3)
    times = np.broadcast_to((stamp + fired_tau)[:, None], (n, b)).reshape(-1)
    idx = np.flatnonzero(live)
    hits = scene.cast(origins[idx], d_world[idx], times[idx])
    r = hits.distance.astype(np.float64)
    label = hits.label.copy()
    refl = hits.reflectivity.astype(np.float64)
    normal = hits.normal.astype(np.float64)
    dynamic = hits.dynamic.copy()
    m = len(idx)

    # fences: some rays pass through to what is behind
    fence = np.flatnonzero((label == Label.FENCE) & (rng.random(m) < config.fence_pass))
    if len(fence):
        step = r[fence] + 0.05
        h2 = scene.cast(origins[idx[fence]] + step[:, None] * d_world[idx[fence]], d_world[idx[fence]], times[idx[fence]])
        r[fence] = step + h2.distance
        label[fence] = h2.label
        refl[fence] = h2.reflectivity
        normal[fence] = h2.normal
        dynamic[fence] = h2.dynamic
    # glass (car and facade windows): mostly no return, or one from behind the pane
    glass = np.flatnonzero(np.isfinite(r) & (hits.material == GLASS))
    if len(glass):
        u = rng.random(len(glass))
        gone = u < config.glass_loss
        inside = (u >= config.glass_loss) & (u < config.glass_loss + config.glass_behind)
        r[glass[gone]] = np.inf
        gi = glass[inside]
        r[gi] += rng.uniform(0.3, 3.0, len(gi))
        refl[gi] = rng.uniform(0.05, 0.3, len(gi))
        normal[gi] = -d_world[idx[gi]]
        refl[glass[~gone & ~inside]] *= 0.5
    hit = np.isfinite(r)
    dw = d_world[idx]
    cos_inc = np.clip(np.abs(normal[:, 0] * dw[:, 0] + normal[:, 1] * dw[:, 1] + normal[:, 2] * dw[:, 2]), 0.0, 1.0)
    cos_inc = np.where(hit, cos_inc, 1.0)
    # leaves: returns from inside the crown
    veg = hit & (label == Label.VEGETATION)
    if config.vegetation_depth_m > 0 and np.any(veg):
        r[veg] += np.minimum(rng.exponential(config.vegetation_depth_m, veg.sum()), 2.0)
        cos_inc[veg] = rng.uniform(0.2, 1.0, veg.sum())
    rr = np.where(hit, r, 1.0)
    tan_inc = np.minimum(np.sqrt(np.maximum(1.0 - cos_inc**2, 0.0)) / np.maximum(cos_inc, 1e-3), 5.0)
    sigma = np.sqrt(config.range_noise_m**2 + (0.5 * rr * config.beam_divergence * tan_inc) ** 2)
    noisy = rr + sigma * rng.standard_normal(m) + laser_range_offsets(config)[idx % b]
    # detection
    strength = refl * (0.3 + 0.7 * cos_inc) / np.maximum(rr, 0.5) ** 2
    with np.errstate(divide="ignore"):
        z = (np.log(np.maximum(strength, 1e-30)) - np.log(config.detect_threshold)) / 0.35
    p_detect = 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))
    u_drop = rng.random(m)
    u_det = rng.random(m)
    keep = hit & (u_det < p_detect) & (u_drop >= config.dropout)
    keep &= (noisy >= config.min_range) & (noisy <= config.max_range)
    # intensity
    far = config.intensity_far_level
    falloff = far + (1.0 - far) / (1.0 + (rr / config.intensity_range_m) ** config.intensity_range_power)
    beam = idx % b
    upper = (np.asarray(config.elevations_deg) > _UPPER_BLOCK_BELOW)[beam]
    lo = np.where(upper, config.intensity_near_upper_m[0], config.intensity_near_lower_m[0])
    hi = np.where(upper, config.intensity_near_upper_m[1], config.intensity_near_lower_m[1])
    x = np.clip((rr - lo) / np.maximum(hi - lo, 1e-6), 0.0, 1.0)
    falloff = falloff * x * x * (3.0 - 2.0 * x)
    gain = config.intensity_gain * _beam_gains(b, config.beam_gain_spread)[beam]
    inten = gain * refl * (1.0 - config.lambert + config.lambert * cos_inc) * falloff
    inten = inten * (1.0 + 0.08 * rng.standard_normal(m)) + 0.015 * rng.standard_normal(m)
    with np.errstate(divide="ignore"):
        zz = (np.log(np.maximum(strength, 1e-30)) - np.log(config.zero_intensity_strength)) / 0.6
    weak = rng.random(m) < 1.0 / (1.0 + np.exp(np.clip(zz, -50, 50)))
    inten = np.where((inten < config.intensity_floor) | weak, 0.0, inten)
    inten = np.round(np.clip(inten, 0.0, 0.99) * 100.0) / 100.0

    # assemble, ring-major (ring 0 = top), each ring in firing order
    pos_full = np.full(n * b, -1, dtype=np.int64)
    pos_full[idx[keep]] = np.flatnonzero(keep)
    rm = np.flatnonzero((pos_full >= 0).reshape(n, b).T)  # beam * n + col
    beam, col = np.divmod(rm, n)
    flat = col * b + beam
    sel = pos_full[flat]
    pts = np.empty((len(flat), 4), dtype=np.float32)
    xyz = noisy[sel][:, None] * d_loc.reshape(-1, 3)[flat]
    xyz[:, 2] += config.emitter_height
    pts[:, :3] = xyz
    pts[:, 3] = inten[sel]
    return SimScan(
        frame=int(trajectory.frames[i]),
        stamp=stamp,
        points=pts,
        point_time=tau[col].astype(np.float32),
        ring=beam.astype(np.uint16),
        pose=trajectory.poses[i].copy(),
        label=label[sel].astype(np.uint8),
        dynamic=dynamic[sel].astype(bool),
        column=col.astype(np.uint16),
    )
