"""Vectorised triangle-mesh primitives for the procedural scene (numpy only).

Every function builds ``n`` instances at once and returns ``(vertices (V, 3) float64,
triangles (T, 3) int64)`` plus, where useful, the instance index of each triangle, so per-object
materials can be attached with one ``np.repeat``. Winding is not significant: Open3D's
``RaycastingScene`` (Embree) hits both sides, and :mod:`.scene` orients normals towards the ray.
"""

from __future__ import annotations

import numpy as np

__all__ = ["boxes", "prisms", "ellipsoids", "gable_roofs", "extrude", "merge"]

_BOX_CORNERS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
    dtype=np.float64,
)
_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [1, 2, 6], [1, 6, 5],
     [0, 4, 7], [0, 7, 3], [0, 1, 5], [0, 5, 4], [3, 7, 6], [3, 6, 2]],
    dtype=np.int64,
)


def _instances(faces: np.ndarray, n: int, nv: int) -> tuple[np.ndarray, np.ndarray]:
    tri = (faces[None, :, :] + nv * np.arange(n)[:, None, None]).reshape(-1, 3)
    owner = np.repeat(np.arange(n), len(faces))
    return tri, owner


def _placed(local: np.ndarray, centre: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(n, k, 3) object-frame vertices turned by each object's yaw about z and moved to its centre."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    v = np.empty_like(local)
    v[..., 0] = c * local[..., 0] - s * local[..., 1]
    v[..., 1] = s * local[..., 0] + c * local[..., 1]
    v[..., 2] = local[..., 2]
    return v + centre[:, None, :]


def boxes(centre: np.ndarray, half: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented boxes (yaw about z): ``centre`` (n,3), ``half`` extents (n,3), ``yaw`` (n,)."""
    centre, half, yaw = np.atleast_2d(centre), np.atleast_2d(half), np.atleast_1d(yaw)
    n = len(centre)
    local = _BOX_CORNERS[None, :, :] * half[:, None, :]
    v = _placed(local, centre, yaw)
    tri, owner = _instances(_BOX_FACES, n, 8)
    return v.reshape(-1, 3), tri, owner


def prisms(base: np.ndarray, radius: np.ndarray, height: np.ndarray, sides: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertical regular prisms (poles, trunks) standing on ``base`` (n,3), with a top cap."""
    base, radius, height = np.atleast_2d(base), np.atleast_1d(radius), np.atleast_1d(height)
    n = len(base)
    a = 2.0 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(a), np.sin(a)], axis=-1)  # (sides, 2)
    v = np.zeros((n, 2 * sides + 1, 3))
    v[:, :sides, :2] = ring[None] * radius[:, None, None]
    v[:, sides : 2 * sides, :2] = ring[None] * radius[:, None, None]
    v[:, sides : 2 * sides, 2] = height[:, None]
    v[:, 2 * sides, 2] = height
    v += base[:, None, :]
    f = []
    for k in range(sides):
        k1 = (k + 1) % sides
        f += [[k, k1, sides + k1], [k, sides + k1, sides + k], [sides + k, sides + k1, 2 * sides]]
    tri, owner = _instances(np.array(f, dtype=np.int64), n, 2 * sides + 1)
    return v.reshape(-1, 3), tri, owner


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5.0**0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    mid: dict[tuple[int, int], int] = {}

    def midpoint(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in mid:
            m = verts[i] + verts[j]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    faces = []
    for a, b, c in f:
        ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
        faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(verts), np.array(faces, dtype=np.int64)


_ICO_V, _ICO_F = _icosphere()  # 42 vertices, 80 faces


def ellipsoids(centre: np.ndarray, radii: np.ndarray, bumps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Low-poly ellipsoids (tree crowns, bushes); ``bumps`` (n, 42) scales each vertex radially."""
    centre, radii = np.atleast_2d(centre), np.atleast_2d(radii)
    n = len(centre)
    v = _ICO_V[None, :, :] * radii[:, None, :]
    if bumps is not None:
        v = v * bumps[:, :, None]
    v = v + centre[:, None, :]
    tri, owner = _instances(_ICO_F, n, len(_ICO_V))
    return v.reshape(-1, 3), tri, owner


N_BUMPS = len(_ICO_V)


def gable_roofs(centre: np.ndarray, half: np.ndarray, yaw: np.ndarray, rise: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gable roofs: eaves rectangle at ``centre`` z (half extents ``half[:, :2]``), ridge along x."""
    centre, half, yaw, rise = np.atleast_2d(centre), np.atleast_2d(half), np.atleast_1d(yaw), np.atleast_1d(rise)
    n = len(centre)
    hx, hy = half[:, 0], half[:, 1]
    z0 = np.zeros(n)
    local = np.stack(
        [np.stack([-hx, -hy, z0], -1), np.stack([hx, -hy, z0], -1), np.stack([hx, hy, z0], -1),
         np.stack([-hx, hy, z0], -1), np.stack([-hx, z0, rise], -1), np.stack([hx, z0, rise], -1)],
        axis=1,
    )
    v = _placed(local, centre, yaw)
    f = np.array([[0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]], dtype=np.int64)
    tri, owner = _instances(f, n, 6)
    return v.reshape(-1, 3), tri, owner


def extrude(pos: np.ndarray, lat: np.ndarray, up: np.ndarray, u: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sweep the cross-section polyline ``(u_j, z_j)`` along a path (``pos``, ``lat``, ``up``: (K,3)).

    Returns vertices (K*P, 3), triangles, and per triangle its profile segment j (0..P-2) and
    path step k (0..K-2), for materials that vary across (markings) or along (dashes) the path.
    """
    K, P = len(pos), len(u)
    v = pos[:, None, :] + u[None, :, None] * lat[:, None, :] + z[None, :, None] * up[:, None, :]
    k = np.arange(K - 1)[:, None]
    j = np.arange(P - 1)[None, :]
    a = k * P + j
    b = (k + 1) * P + j
    quads = np.stack([a, b, b + 1, a + 1], axis=-1).reshape(-1, 4)
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=0)
    seg = np.tile(np.broadcast_to(j, (K - 1, P - 1)).reshape(-1), 2)
    step = np.tile(np.broadcast_to(k, (K - 1, P - 1)).reshape(-1), 2)
    return v.reshape(-1, 3), tri, seg, step


def merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate (vertices, triangles) meshes into one."""
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    vs, ts, off = [], [], 0
    for v, t in parts:
        vs.append(v)
        ts.append(t + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(ts)
