"""Alignment errors of a pose estimate, the feedback signal of Inferred Attention Fusion.

INAF gates the two odometry branches with ``w = sigmoid(f((e - mu_e) / sigma_e))``
where ``e`` holds the paper's three alignment losses of the current pose
(Sec. "Inferred Attention Fusion (Proposed Method)", the ``align`` block after
"The equations for these loss functions are given by"); at inference a few
gradient steps on the gating network minimise their sum ``E`` (the equation
right after it).  For a correspondence ``(p, q)`` with source normal ``n_p``
and target normal ``n_q`` and a pose ``(R, t)`` mapping source into target:

* point-to-point:  ``|| R p + t - q ||^2``
* point-to-plane:  ``((R p + t - q) . n_q)^2``
* plane-to-plane:  ``|| R n_p - n_q ||^2``

each a mean over the correspondences (the paper's ``1 / n_k`` sum).  The
paper writes the last one as ``|n . p_hat - n_p|_2^2``: a squared 2-norm of a
vector difference, with ``n_p`` (as in the point-to-plane line) the target
normal, so ``n . p_hat`` is read as the source normal carried by the
estimated pose.  It is not the symmetric / generalised-ICP form
``((R p + t - q) . (n_q + R n_p))^2``: it compares plane orientations and
depends on the rotation only, which is what it adds to the other two.

Correspondences are found once, at an initial guess, and then held fixed, so
the losses are smooth functions of the pose (differentiable in torch:
:func:`inaf_batch.nn.losses.alignment_errors_torch`).  Normals are PCA
normals of the ``k`` nearest neighbours, oriented towards the sensor (the
cloud's origin); the source normals are further flipped to agree with the
target normals under the guess, since the plane-to-plane term is
sign-sensitive.

Cost, measured on KITTI 00 frames 1 -> 0 (~121k / ~122k points, 2048 source
points, k = 10, one thread, 2 shared cores): ``find_correspondences`` takes
about 75 ms, nearly all of it building the two KD-trees (target and source);
the losses themselves take ~0.1 ms (numpy) and ~0.7 ms (torch, with backward).
Along a drive each scan is the source of one pair and the target of the next,
so pass :class:`IndexedCloud` s (:func:`index_cloud`) to build its tree once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from inaf_batch.errors import InafError

__all__ = [
    "ERROR_NAMES",
    "AlignmentConfig",
    "Correspondences",
    "IndexedCloud",
    "TooFewCorrespondences",
    "alignment_energy",
    "alignment_errors",
    "estimate_normals",
    "find_correspondences",
    "index_cloud",
    "subsample_indices",
]

ERROR_NAMES = ("point_to_point", "point_to_plane", "plane_to_plane")  # order of the error vector e


@dataclass(frozen=True)
class AlignmentConfig:
    """How correspondences are drawn; fixed per run so ``e`` is comparable across frames."""

    points: int = 2048  # source points subsampled with a seeded generator
    max_distance: float = 1.0  # correspondence gate (m) after applying the initial guess
    normal_neighbours: int = 10  # k for the PCA normals of target and source
    min_correspondences: int = 50
    seed: int = 0


@dataclass(frozen=True)
class Correspondences:
    """Fixed point pairs; the losses are evaluated on these for any pose."""

    source: np.ndarray  # (M, 3) source points, source sensor frame
    target: np.ndarray  # (M, 3) matched target points, target frame
    target_normals: np.ndarray  # (M, 3) unit
    source_normals: np.ndarray  # (M, 3) unit, source frame
    overlap: float  # share of the subsampled source points matched within max_distance

    def __len__(self) -> int:
        return int(self.source.shape[0])


class TooFewCorrespondences(InafError):
    """Fewer pairs than ``min_correspondences``: the losses would say little about the pose."""


def _xyz(points: np.ndarray) -> np.ndarray:
    """First three columns as float64, non-finite rows dropped."""
    xyz = np.asarray(points, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got {xyz.shape}")
    xyz = xyz[:, :3]
    return xyz[np.isfinite(xyz).all(axis=1)]


def _pca_normals(tree: cKDTree, cloud: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """Normals at ``queries`` from their ``k`` nearest ``cloud`` points, facing the origin."""
    k = min(k, cloud.shape[0])
    if k < 3:
        raise ValueError(f"need at least 3 neighbours for a normal, got {k}")
    _, idx = tree.query(queries, k=k, workers=1)
    nb = cloud[idx]  # (Q, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("qki,qkj->qij", nb, nb) / k
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vecs[:, :, 0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # A sensor sees the side of a surface facing it: orient n so that n . (0 - x) >= 0.
    flip = np.einsum("qi,qi->q", normals, queries) > 0.0
    normals[flip] *= -1.0
    return normals


def estimate_normals(points: np.ndarray, k: int) -> np.ndarray:
    """(N, 3) unit PCA normals (smallest-eigenvalue eigenvector of the k-NN covariance), facing the origin."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return _pca_normals(cKDTree(xyz), xyz, xyz, k)


def subsample_indices(n: int, count: int, seed: int) -> np.ndarray:
    """Sorted indices of ``count`` of ``n`` points: seeded, so the same scan gives the same pairs."""
    if count >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=count, replace=False))


@dataclass(frozen=True, eq=False)
class IndexedCloud:
    """A cloud's finite xyz (float64) with its KD-tree, built once for every pair it takes part in."""

    points: np.ndarray  # (N, 3)
    tree: cKDTree


def index_cloud(points: np.ndarray | IndexedCloud) -> IndexedCloud:
    """``points`` (N, 3+) as an :class:`IndexedCloud`; one already indexed is returned as it is."""
    if isinstance(points, IndexedCloud):
        return points
    xyz = _xyz(points)
    return IndexedCloud(points=xyz, tree=cKDTree(xyz))


def find_correspondences(
    source: np.ndarray | IndexedCloud,
    target: np.ndarray | IndexedCloud,
    guess: np.ndarray,
    config: AlignmentConfig = AlignmentConfig(),
) -> Correspondences:
    """Nearest target point of each subsampled source point under ``guess`` (source -> target), gated.

    ``source`` and ``target`` are (N, 3+) arrays or clouds from :func:`index_cloud`, whose trees
    are reused (the results are the same either way).
    Raises :class:`TooFewCorrespondences` below ``config.min_correspondences`` pairs.
    """
    src, tgt = index_cloud(source), index_cloud(target)
    guess = np.asarray(guess, dtype=np.float64)
    R, t = guess[:3, :3], guess[:3, 3]
    sub = src.points[subsample_indices(src.points.shape[0], config.points, config.seed)]
    dist, idx = tgt.tree.query(sub @ R.T + t, k=1, distance_upper_bound=config.max_distance, workers=1)
    keep = np.isfinite(dist)
    overlap = float(keep.mean()) if sub.shape[0] else 0.0
    if keep.sum() < config.min_correspondences:
        raise TooFewCorrespondences(
            f"{int(keep.sum())} of {sub.shape[0]} source points within {config.max_distance} m "
            f"(need {config.min_correspondences})"
        )
    p, q = sub[keep], tgt.points[idx[keep]]
    k = config.normal_neighbours
    n_q = _pca_normals(tgt.tree, tgt.points, q, k)
    n_p = _pca_normals(src.tree, src.points, p, k)
    disagree = np.einsum("mi,mi->m", n_p @ R.T, n_q) < 0.0
    n_p[disagree] *= -1.0
    return Correspondences(source=p, target=q, target_normals=n_q, source_normals=n_p, overlap=overlap)


def alignment_errors(pose: np.ndarray, c: Correspondences) -> np.ndarray:
    """(3,) mean [point-to-point, point-to-plane, plane-to-plane] losses of ``pose`` (source -> target).

    Point-to-point ``|Rp+t-q|^2``, point-to-plane ``((Rp+t-q).n_q)^2`` and
    plane-to-plane ``|R n_p - n_q|^2``: the paper's three loss equations in
    the INAF section (its ``|n . p_hat - n_p|_2^2``, see the module docstring).
    """
    pose = np.asarray(pose, dtype=np.float64)
    R, t = pose[:3, :3], pose[:3, 3]
    r = c.source @ R.T + t - c.target
    point = np.einsum("mi,mi->m", r, r)
    plane = np.einsum("mi,mi->m", r, c.target_normals) ** 2
    dn = c.source_normals @ R.T - c.target_normals
    orient = np.einsum("mi,mi->m", dn, dn)
    return np.array([point.mean(), plane.mean(), orient.mean()])


def alignment_energy(errors: np.ndarray, weights: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> float:
    """Weighted sum of the three losses: the paper's ``E`` (all weights 1)."""
    return float(np.dot(np.asarray(errors, dtype=np.float64), np.asarray(weights, dtype=np.float64)))
