"""Scan-to-local-map point-to-plane ICP odometry (the geometric half of ICP-QE).

KISS-ICP's structure with a point-to-plane objective; ``register_frame`` is:

1. **select** - the returns within ``[min_range, max_range]``, then the first
   point per voxel at ``map_voxel_factor * voxel_size`` (the points added to the
   map; :meth:`ScanToMapOdometry.map_point_indices`, so that a caller can deskew
   only those) and, from those, at ``source_voxel_factor * voxel_size`` (the
   points registered);
3. **predict** - constant velocity: ``pose_{t-1} @ relative_{t-1}``, scaled by the
   ratio of the times between the stamps where they are given (a dropped frame: twice it);
4. **register** - robust (IRLS) Gauss-Newton point-to-plane ICP of the source
   against the world-frame local map (:mod:`.voxel_map`), correspondences
   within ``correspondence_factor * sigma``, Tukey kernel at
   ``kernel_scale * sigma`` (optionally refined at the residuals' own MAD
   scale, ``mad_scale``);
5. **adapt** - ``sigma`` from the deviation between prediction and estimate
   (KISS-ICP's adaptive threshold);
6. **map** - insert the map points at the estimated pose, crop around it.

Engine choice, measured on the 10 KITTI frames on 2 cores: Open3D's
``registration_icp`` (PointToPlane + robust kernel) is not bit-reproducible
(one fixed source/target/initial guess gave 50 different transforms in 50
runs, ~1e-15 apart, even with OMP_NUM_THREADS=1), rebuilds its KD-tree on
every call (``KDTreeFlann`` on a 37k-point map: ~11 ms against ~3 ms for
``scipy.spatial.cKDTree``) and needs ~20 iterations of ~0.45 ms; the tensor
``o3d.t.pipelines.registration.icp`` took ~48 ms per frame, Open3D's voxel
downsampling ~4 ms against ~2 ms for :func:`.voxel_map.voxel_down_sample`.
So the Gauss-Newton iterations run in numpy (a 6x6 solve on a few thousand
correspondences, einsum reductions in a fixed order) against the map's
cKDTrees, and the whole pipeline is bit-deterministic.

Input points are ``(N, 3)`` (extra columns are ignored) float32/float64 in the
sensor frame; poses are 4x4 float64 with world = frame 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from inaf_batch.geometry import se3

from .quality import RegistrationQuality, compute_quality, point_to_plane_jacobians
from .voxel_map import NearestMemo, VoxelHashMap, voxel_down_sample, voxel_first_indices

__all__ = [
    "IcpConfig",
    "RegistrationQuality",
    "FrameRegistration",
    "AdaptiveThreshold",
    "ScanToMapOdometry",
    "align_point_to_plane",
    "kernel_weights",
]

KERNELS = ("tukey", "huber", "cauchy", "none")
# 95%-Gaussian-efficiency tuning constants, in units of the residual scale
_TUNING = {"tukey": 4.685, "huber": 1.345, "cauchy": 2.385, "none": 1.0}


@dataclass(frozen=True)
class IcpConfig:
    """Parameters of :class:`ScanToMapOdometry` (defaults measured on KITTI HDL-64).

    voxel_size:            map voxel edge, m (KISS-ICP: max_range / 100).
    max_range, min_range:  returns kept, m (min_range drops the car's own
                           returns on KITTI; the lowest HDL-64 ground ring is
                           at ~3.7 m, so 3 m loses no ground).
    max_iterations:        Gauss-Newton iterations per frame at most.
    convergence:           stop when the update's norm |(omega, v)| (rad, m)
                           falls below this.
    reassociate:           correspondences are searched anew once the
                           updates since the last search sum to more than
                           this (|(omega, v)|; 0: every iteration).
    degeneracy:            pose directions whose eigenvalue of the weighted
                           J^T J is below this times the summed robust
                           weights (i.e. constrained by fewer than ~0.01% of
                           the correspondences) are not updated: they keep
                           the constant-velocity prediction.  Only a guard
                           against truly unconstrained directions: at 5e-3
                           it froze weakly-but-validly constrained mixed
                           rotation/translation directions of the mixed-unit
                           J^T J at the prediction, which is wrong whenever the
                           motion changes (a turn starting or ending: 1-3 deg
                           per-pair jumps on simulated KITTI 00/07 and the
                           loop, t_err 12-41 %).
    kernel:                robust kernel on point-to-plane residuals:
                           "tukey" | "huber" | "cauchy" | "none".
    kernel_scale:          kernel scale as a fraction of the adaptive sigma
                           (the scale itself, or its cap with mad_scale).
    mad_scale:             once converged, re-estimate the kernel scale as
                           the kernel's 95%-efficiency constant times the
                           residuals' MAD-based sigma, capped by
                           kernel_scale * sigma and floored at
                           min_kernel_scale (m), and iterate on.  Off by
                           default: with rolling-shutter (un-deskewed) scans
                           in turns the narrow scale keeps the ground and
                           mutes the walls, so rotation errors grew (0.47 vs
                           0.37 deg worst pair on simulated KITTI 07).
    correspondence_factor: correspondence search radius = factor * sigma.
    initial_threshold:     sigma before any motion was observed, m.
    min_motion:            model deviations below this (m) do not update sigma.
    max_points_per_voxel:  map points per voxel at most (also sets the
                           sub-cell spacing voxel / round(sqrt(N))).
    map_voxel_factor:      map points: first point per voxel of
                           factor * voxel_size.
    source_voxel_factor:   registered points: the same at factor * voxel_size
                           (taken from the map points).
    normal_neighbors:      map neighbours used for a point's normal.
    normal_radius_factor:  those neighbours lie within factor * voxel_size.
    num_threads:           KD-tree query threads (0 = all CPUs available);
                           results do not depend on it; 1 measured fastest
                           (scipy starts threads on every query).
    """

    voxel_size: float = 1.0
    max_range: float = 100.0
    min_range: float = 3.0
    max_iterations: int = 50
    convergence: float = 1e-4
    reassociate: float = 1e-2
    degeneracy: float = 1e-4
    kernel: str = "tukey"
    kernel_scale: float = 0.5
    mad_scale: bool = False
    min_kernel_scale: float = 0.02
    correspondence_factor: float = 3.0
    initial_threshold: float = 2.0
    min_motion: float = 0.1
    max_points_per_voxel: int = 20
    map_voxel_factor: float = 0.5
    source_voxel_factor: float = 1.5
    normal_neighbors: int = 10
    normal_radius_factor: float = 1.0
    num_threads: int = 1

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        positive = (
            "voxel_size",
            "max_range",
            "convergence",
            "kernel_scale",
            "correspondence_factor",
            "initial_threshold",
            "map_voxel_factor",
            "source_voxel_factor",
            "normal_radius_factor",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("need 0 <= min_range < max_range")
        if self.max_iterations < 1 or self.max_points_per_voxel < 1 or self.normal_neighbors < 3:
            raise ValueError("max_iterations, max_points_per_voxel >= 1; normal_neighbors >= 3")
        if min(self.min_motion, self.num_threads, self.reassociate, self.degeneracy) < 0:
            raise ValueError("min_motion, num_threads, reassociate, degeneracy must be >= 0")


@dataclass(frozen=True)
class FrameRegistration:
    """Result of registering one frame.

    relative: T_{t-1,t} = inv(previous_pose) @ pose, so that
              ``pose == previous_pose @ relative`` up to rounding (~1e-15);
              identity for the first frame.
    pose:     world pose of frame t (world = frame 0).
    quality:  :class:`RegistrationQuality` of the final correspondences.
    """

    relative: np.ndarray
    pose: np.ndarray
    quality: RegistrationQuality = field(default_factory=RegistrationQuality.none)


def kernel_weights(residuals: np.ndarray, kernel: str, scale: float) -> np.ndarray:
    """IRLS weights w(r) = rho'(r)/r of the robust kernel at ``scale``."""
    if kernel == "none":
        return np.ones_like(residuals)
    if kernel == "tukey":
        u = residuals / scale
        w = 1.0 - u * u
        return np.where(np.abs(u) < 1.0, w * w, 0.0)
    if kernel == "huber":
        a = np.abs(residuals)
        return np.where(a <= scale, 1.0, scale / np.maximum(a, 1e-300))
    if kernel == "cauchy":
        u = residuals / scale
        return 1.0 / (1.0 + u * u)
    raise ValueError(f"unknown kernel {kernel!r}")


def _truncated_solve(hess: np.ndarray, grad: np.ndarray, floor: float) -> np.ndarray | None:
    """Gauss-Newton step ``-H^+ g`` restricted to the eigen-directions of H
    with eigenvalue above ``floor`` (the others keep the current estimate,
    i.e. the constant-velocity prediction in a degenerate scene)."""
    evals, evecs = np.linalg.eigh(hess)
    keep = evals > max(floor, 1e-12 * float(evals[-1]))
    if not keep.any():
        return None
    v = evecs[:, keep]
    delta = -(v @ ((v.T @ grad) / evals[keep]))
    return delta if np.all(np.isfinite(delta)) else None


def align_point_to_plane(
    source: np.ndarray,
    voxel_map: VoxelHashMap,
    initial_guess: np.ndarray,
    max_correspondence_distance: float,
    kernel: str,
    kernel_scale: float,
    max_iterations: int,
    convergence: float,
    reassociate: float = 0.0,
    degeneracy: float = 0.0,
    mad_scale: bool = False,
    min_kernel_scale: float = 0.0,
) -> tuple[np.ndarray, RegistrationQuality]:
    """Robust Gauss-Newton point-to-plane ICP of sensor-frame ``source`` to the map.

    Each iteration: transform, nearest map point within the correspondence
    distance (KD-tree), IRLS-weighted 6x6 normal equations (einsum: fixed
    summation order), step restricted to the non-degenerate eigen-directions
    (eigenvalue > ``degeneracy`` x summed weights), update
    ``T <- Exp(delta) T``.  Correspondences are
    searched anew only once the pose has moved by more than ``reassociate``
    (sum of |(omega, v)| of the updates) since the last search; in between
    only the Gauss-Newton/IRLS step is repeated (the KD-tree query is most of
    an iteration's cost, and a sub-centimetre pose change rarely changes a
    nearest neighbour).  With ``mad_scale``, once converged the kernel scale
    drops to the residuals' own (MAD) scale and the iterations continue.

    Returns the world pose and the quality of the last correspondences at
    that pose; inliers are those with |residual| <= the MAD-based Tukey
    scale (~4.7 x the residuals' MAD sigma, >= ``min_kernel_scale``, capped
    by ``kernel_scale``; with ``mad_scale`` the one of the refinement,
    otherwise taken from the final residuals), whatever the kernel.
    """
    rot = initial_guess[:3, :3].copy()
    trans = initial_guess[:3, 3].copy()
    iterations = 0
    sel = np.empty(0, dtype=np.intp)
    targets = normals = np.empty((0, 3))
    moved = math.inf  # |(omega, v)| accumulated since the last correspondence search
    memo = NearestMemo()  # later searches of this frame ask the trees only where a neighbour may change
    scale = inlier = kernel_scale
    refine = mad_scale and kernel != "none"
    refine_quality = not refine  # the quality's inlier scale still to set from the MAD
    for iterations in range(1, max_iterations + 1):
        if moved > reassociate:
            world = source @ rot.T + trans
            sel, targets, normals = voxel_map.correspondences(world, max_correspondence_distance, memo)
            if len(sel) < 6:
                break
            matched = source[sel]
            moved = 0.0
        residuals, jac = point_to_plane_jacobians(matched @ rot.T + trans, targets, normals)
        w = kernel_weights(residuals, kernel, scale)
        wj = jac * w[:, None]
        hess = np.einsum("ki,kj->ij", wj, jac)
        grad = np.einsum("ki,k->i", wj, residuals)
        delta = _truncated_solve(hess, grad, degeneracy * float(w.sum()))
        if delta is None:
            break
        d_rot = se3.so3_exp(delta[:3])
        rot = d_rot @ rot
        trans = d_rot @ trans + delta[3:]
        step = math.sqrt(float(delta @ delta))
        moved += step
        if step < convergence:
            if not refine:
                break
            # Converged with the wide, sigma-based kernel: refine with the
            # scale of the residuals themselves (MAD), never wider.  Not from
            # the start: while the prediction error dominates, the ground's
            # small residuals would set a scale that mutes the informative ones.
            refine = False
            sigma_r = 1.4826 * float(np.median(np.abs(residuals)))
            scale = min(kernel_scale, max(min_kernel_scale, _TUNING[kernel] * sigma_r))
            inlier = min(kernel_scale, max(min_kernel_scale, _TUNING["tukey"] * sigma_r))
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = trans
    world = source[sel] @ rot.T + trans if len(sel) else np.empty((0, 3))
    if refine_quality and len(sel):
        # No MAD refinement ran: the quality's inliers still use the MAD-based
        # Tukey scale of the final residuals (the pose does not depend on it).
        final = np.einsum("ij,ij->i", normals, world - targets)
        sigma_r = 1.4826 * float(np.median(np.abs(final)))
        inlier = min(kernel_scale, max(min_kernel_scale, _TUNING["tukey"] * sigma_r))
    quality = compute_quality(world, targets, normals, len(source), iterations, inlier)
    return pose, quality


class AdaptiveThreshold:
    """KISS-ICP's adaptive sigma: RMS of the significant model deviations.

    A model deviation ``inv(prediction) @ estimate`` contributes
    ``|dt| + 2 * max_range * sin(dtheta / 2)`` (the largest point displacement
    it causes within ``max_range``) when that exceeds ``min_motion``.
    """

    def __init__(self, initial_threshold: float, min_motion: float, max_range: float) -> None:
        self.initial_threshold = float(initial_threshold)
        self.min_motion = float(min_motion)
        self.max_range = float(max_range)
        self._sse = 0.0
        self._samples = 0

    @property
    def sigma(self) -> float:
        if self._samples == 0:
            return self.initial_threshold
        return math.sqrt(self._sse / self._samples)

    def update(self, deviation: np.ndarray) -> None:
        cos_theta = np.clip((np.trace(deviation[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        theta = math.acos(float(cos_theta))
        error = float(np.linalg.norm(deviation[:3, 3])) + 2.0 * self.max_range * math.sin(
            theta / 2.0
        )
        if error > self.min_motion:
            self._sse += error * error
            self._samples += 1


def _interval(previous: float | None, stamp: float | None) -> float | None:
    """Seconds between two stamps; None where one is unknown or they do not increase."""
    if previous is None or stamp is None or not stamp > previous:
        return None
    return stamp - previous


class ScanToMapOdometry:
    """Frame-by-frame LiDAR odometry: scan-to-local-map point-to-plane ICP.

    >>> odo = ScanToMapOdometry()
    >>> for scan in scans:                      # (N,3) sensor-frame points
    ...     reg = odo.register_frame(scan)      # reg.pose, reg.relative, reg.quality
    """

    def __init__(self, config: IcpConfig = IcpConfig()) -> None:
        self.config = config
        self.local_map = VoxelHashMap(
            config.voxel_size,
            config.max_range,
            config.max_points_per_voxel,
            normal_neighbors=config.normal_neighbors,
            normal_radius=config.normal_radius_factor * config.voxel_size,
            num_threads=config.num_threads,
        )
        self.threshold = AdaptiveThreshold(
            config.initial_threshold, config.min_motion, config.max_range
        )
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)
        self.last_dt: float | None = None  # s that last_delta took; None without increasing stamps
        self.last_stamp: float | None = None
        self.frames = 0

    # ----------------------------------------------------------------- steps
    def _in_range(self, pts: np.ndarray) -> np.ndarray:
        """Indices of the (N,3) points with ``min_range <= |p| <= max_range``; float32 stays float32
        (the float64 conversion happens on the ~10x fewer points the map takes)."""
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        r2 = x * x
        r2 += y * y
        r2 += z * z
        # (NaN compares False: non-finite returns are dropped too)
        return np.flatnonzero((r2 >= self.config.min_range**2) & (r2 <= self.config.max_range**2))

    def map_point_indices(self, points: np.ndarray) -> np.ndarray:
        """Ascending indices of the scan points the map takes: in range, the first of each map
        voxel.  What :meth:`register_map_points` expects, selected before a per-point correction
        (the deskew) so that the correction runs on ~5x fewer points."""
        pts = _xyz(points)
        near = self._in_range(pts)
        return near[voxel_first_indices(pts[near], self.config.map_voxel_factor * self.config.voxel_size)]

    def _source(self, for_map: np.ndarray) -> np.ndarray:
        return voxel_down_sample(for_map, self.config.source_voxel_factor * self.config.voxel_size)

    def predict(self, dt: float | None = None) -> np.ndarray:
        """Constant-velocity prediction of the world pose of a frame ``dt`` s after the last: the
        last motion, scaled by ``dt / last_dt`` where both are known (after a dropped frame the
        sensor moves twice as far as in the last interval)."""
        if dt is None or self.last_dt is None:
            return self.last_pose @ self.last_delta
        return self.last_pose @ se3.se3_exp((dt / self.last_dt) * se3.se3_log(self.last_delta))

    def register(
        self, source: np.ndarray, guess: np.ndarray
    ) -> tuple[np.ndarray, RegistrationQuality]:
        """Align ``source`` to the local map from ``guess`` (world pose).

        With nothing to register against (first frame, or an empty scan) the
        guess is returned with :meth:`RegistrationQuality.none`.
        """
        if self.local_map.empty or len(source) == 0:
            return guess, RegistrationQuality.none()
        sigma = self.threshold.sigma
        return align_point_to_plane(
            source,
            self.local_map,
            guess,
            max_correspondence_distance=self.config.correspondence_factor * sigma,
            kernel=self.config.kernel,
            kernel_scale=self.config.kernel_scale * sigma,
            max_iterations=self.config.max_iterations,
            convergence=self.config.convergence,
            reassociate=self.config.reassociate,
            degeneracy=self.config.degeneracy,
            mad_scale=self.config.mad_scale,
            min_kernel_scale=self.config.min_kernel_scale,
        )

    def update_map(self, for_map: np.ndarray, pose: np.ndarray) -> None:
        """Insert sensor-frame ``for_map`` at ``pose``; crop around it."""
        world = for_map @ pose[:3, :3].T + pose[:3, 3]
        self.local_map.update(world, origin=pose[:3, 3])

    # ------------------------------------------------------------------ main
    def register_frame(self, points: np.ndarray, stamp: float | None = None) -> FrameRegistration:
        """Register one scan ((N,3) sensor frame; its stamp in s, when known) and add it to the
        local map."""
        pts = _xyz(points)
        return self.register_map_points(pts[self.map_point_indices(pts)], stamp)

    def register_map_points(self, for_map: np.ndarray, stamp: float | None = None) -> FrameRegistration:
        """:meth:`register_frame` from the scan's points at :meth:`map_point_indices` (sensor
        frame, corrected where the caller corrects them)."""
        for_map = np.asarray(for_map, dtype=np.float64)
        source = self._source(for_map)
        dt = _interval(self.last_stamp, stamp)
        guess = self.predict(dt)
        estimate, quality = self.register(source, guess)
        if self.frames > 0:
            self.threshold.update(se3.inverse(guess) @ estimate)
        # Projected onto SO(3), so rounding cannot accumulate over thousands of composed frames.
        pose = se3.make_pose(se3.orthonormalize(estimate[:3, :3]), estimate[:3, 3])
        relative = se3.inverse(self.last_pose) @ pose
        self.update_map(for_map, pose)
        self.last_delta = relative
        self.last_dt = dt
        self.last_stamp = stamp
        self.last_pose = pose
        self.frames += 1
        return FrameRegistration(relative=relative.copy(), pose=pose.copy(), quality=quality)


def _xyz(points: np.ndarray) -> np.ndarray:
    """The (N,3) coordinates of (N,>=3) points, float32 kept, other types as float64."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be (N, 3), got shape {pts.shape}")
    if pts.dtype not in (np.float32, np.float64):
        pts = pts.astype(np.float64)
    return pts[:, :3]
