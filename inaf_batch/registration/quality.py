"""Registration quality features from point-to-plane correspondences (numpy).

For a correspondence (world-frame source point ``p_i``, map point ``m_i``,
map normal ``n_i``) the point-to-plane residual is ``r_i = n_i . (p_i - m_i)``
and its Jacobian with respect to a left-multiplied perturbation
``(omega, v)`` of the pose (rotation first) is

    J_i = [ (p_i x n_i)^T , n_i^T ]          (1 x 6)

The 6x6 normal matrix ``J^T J`` is the information the scan carries about the
pose: a (near-)zero eigenvalue means a direction the geometry does not
constrain (degeneracy: a corridor leaves translation along it free, a flat
ground plane leaves x, y and yaw free).  Note its mixed units: the rotation
block scales with squared range (m^2), the translation block is unitless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["RegistrationQuality", "point_to_plane_jacobians", "compute_quality"]


@dataclass(frozen=True)
class RegistrationQuality:
    """Quality of one scan-to-map registration.

    fitness:         share of the (downsampled) source points with an inlier
                     correspondence, in [0, 1].  A correspondence is the
                     nearest map point within the search radius (3 sigma)
                     that has a normal; an inlier one has a point-to-plane
                     residual within the final Tukey scale (the robust
                     refinement's ~4.7 x residual sigma, >= 2 cm, capped by
                     kernel_scale x sigma).
    inlier_rmse:     RMS of the point-to-plane residuals of the inliers, m.
    correspondences: number of inlier correspondences.
    eigenvalues:     eigenvalues of the unweighted point-to-plane normal
                     matrix J^T J of the inliers at the solution, ascending,
                     clipped at 0 (rotation block in m^2, translation block
                     unitless, so compare like with like).
    iterations:      Gauss-Newton iterations run, including those on kept
                     correspondences (>= 1 for a registered frame).

    The first frame (nothing to register against) reports ``fitness=0.0,
    inlier_rmse=0.0, correspondences=0, eigenvalues=(0.0,)*6, iterations=0``
    -- "no evidence", see :meth:`none`.
    """

    fitness: float
    inlier_rmse: float
    correspondences: int
    eigenvalues: tuple[float, float, float, float, float, float]
    iterations: int

    @classmethod
    def none(cls) -> "RegistrationQuality":
        """The record of a frame registered against nothing (first frame)."""
        return cls(0.0, 0.0, 0, (0.0,) * 6, 0)


def point_to_plane_jacobians(
    points: np.ndarray, targets: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (K,) and Jacobians (K,6) of point-to-plane correspondences."""
    residuals = np.einsum("ij,ij->i", normals, points - targets)
    jac = np.empty((len(points), 6), dtype=np.float64)
    jac[:, :3] = np.cross(points, normals)
    jac[:, 3:] = normals
    return residuals, jac


def compute_quality(
    points: np.ndarray,
    targets: np.ndarray,
    normals: np.ndarray,
    num_source: int,
    iterations: int,
    inlier_threshold: float = np.inf,
) -> RegistrationQuality:
    """Quality record from the final correspondences (world-frame arrays).

    Only correspondences with ``|residual| <= inlier_threshold`` count.
    """
    residuals, jac = point_to_plane_jacobians(points, targets, normals)
    inlier = np.abs(residuals) <= inlier_threshold
    residuals, jac = residuals[inlier], jac[inlier]
    k = len(residuals)
    if k == 0 or num_source == 0:
        return RegistrationQuality(0.0, 0.0, 0, (0.0,) * 6, int(iterations))
    # einsum, not BLAS: a fixed, thread-count-independent summation order
    jtj = np.einsum("ki,kj->ij", jac, jac)
    eig = np.clip(np.linalg.eigvalsh(jtj), 0.0, None)
    return RegistrationQuality(
        fitness=float(k / num_source),
        inlier_rmse=float(np.sqrt(np.mean(residuals * residuals))),
        correspondences=int(k),
        eigenvalues=tuple(float(e) for e in eig),  # type: ignore[arg-type]
        iterations=int(iterations),
    )
