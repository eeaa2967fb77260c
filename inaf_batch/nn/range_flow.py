"""DL-PE as learned correspondences: range-image features, a local cost volume, and a weighted
Gauss-Newton solve for the motion (the "flow" range encoder).

A CNN regressing six numbers from two stacked images has to discover matching by itself; on a
few thousand pairs and two cores it learns the mean motion and little else. Here the network
only does what geometry cannot: it describes each pixel (range, intensity, normal: in a tunnel
the lamps and the wall's reflectivity are what show the motion along it), and says how far to
trust each match. The motion then follows from the matches in closed form, so it cannot be a
memorised average.

Per pair (previous image A, current image B, both ``(8, H, W)`` in
:data:`~inaf_batch.geometry.range_image.CHANNELS` order):

1. a shared CNN maps each image to unit-length features on a grid of stride (2, 4): ``(H/2, W/4)``
   cells, each standing for its block's first valid pixel;
2. every cell of B is compared with the cells of A within ``search_rows`` x ``search_cols``
   cells (azimuth wraps around); a softmax over them is the match distribution, and its mean
   over A's points is B's cell's expected point in A's frame;
3. a small head gives each match two weights, point-to-point (``a``) and along the surface
   normal (``b``): a lamp pins all three axes, a plain wall only its normal;
4. Gauss-Newton from the identity minimises ``sum (T q - p)^T A (T q - p) + b (R n . (T q - p))^2``
   over the motion ``T`` (current frame to previous, the training target's convention), with
   ``A = a s^2 (C + s^2 I)^-1`` from the match's covariance ``C`` over its candidates: on a plain
   wall every candidate fits, so the match says where the wall is and not where along it; and a
   learned prior holds at rest what no match shows (a car standing in a plain tunnel);
5. a refinement (:func:`refine`) moves each point by that motion into A's image and takes the
   plane of the pixel it lands on instead of the soft match's: cells are 4 degrees wide, and a
   soft match between them is pulled toward zero motion (trained without it, the solve saw 87 %
   of the distance driven and 56 % of the rotation). The learned point matches stay in the solve:
   along what the surfaces leave free, such as a tunnel's axis, they alone hold the motion.

The encoder's output theta_DL (:data:`THETA_DIM` values) is the motion ``(t, phi)`` followed by
what says how well it is determined: the log diagonals of the solve's translation and rotation
information, the log sums of both weights, the mean match entropy and the share of matched
cells. A downstream head can correct the motion (``base = "dl"``) or fuse it with ICP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from inaf_batch.nn.encoders import CircularConv2d, ResidualBlock, _norm, _Normalized, make_activation
from inaf_batch.nn.pose import so3_exp, vector_from_se3

__all__ = ["CELL", "THETA_DIM", "FlowOutput", "Projection", "RangeFlowEncoder", "cell_points", "gauss_newton", "point_information",
           "refine"]

CELL = (2, 4)  # rows, columns of a feature cell in image pixels
THETA_DIM = 16
_XYZ, _INTENSITY, _NORMAL, _RANGE = slice(0, 3), 3, slice(4, 7), 7
_MASKED = -1.0e4  # cost of a candidate cell with no return (exp underflows to 0 in the softmax)


@dataclass
class FlowOutput:
    """What a pair's solve produced, batched (``N`` cells per image)."""

    relative: Tensor  # (B, 4, 4) float64 motion, current frame to previous (refined)
    coarse: Tensor  # (B, 4, 4) the motion from the learned matches alone
    theta: Tensor  # (B, THETA_DIM)
    probs: Tensor  # (B, N, D) match distribution over the D candidate cells
    points: Tensor  # (B, N, 3) B's cell points, current frame
    candidates: Tensor  # (B, N, D, 3) A's candidate points, previous frame (zero where none)
    expected: Tensor  # (B, N, 3) expected match, previous frame
    weights: Tensor  # (B, N, 2) a, b (zero for cells without a return)
    valid: Tensor  # (B, N) bool: B's cell has a return


def cell_points(image: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """xyz ``(B, 3, h, w)``, normal ``(B, 3, h, w)`` and validity ``(B, h, w)`` of each cell: its
    block's first pixel with a return in row-major order (zeros and False when it has none)."""
    b, _, height, width = image.shape
    rh, cw = CELL
    h, w = height // rh, width // cw

    def blocks(x: Tensor) -> Tensor:  # (B, C, H, W) -> (B, C, h, w, rh * cw)
        c = x.shape[1]
        return x.reshape(b, c, h, rh, w, cw).permute(0, 1, 2, 4, 3, 5).reshape(b, c, h, w, rh * cw)

    has = blocks(image[:, _RANGE : _RANGE + 1]) > 0  # (B, 1, h, w, k)
    first = torch.argmax(has.to(torch.int8), dim=-1, keepdim=True)  # first True (0 when none)
    pick = lambda x: torch.gather(blocks(x), -1, first.expand(-1, x.shape[1], -1, -1, -1)).squeeze(-1)  # noqa: E731
    valid = has.any(dim=-1)[:, 0]
    mask = valid[:, None].to(image.dtype)
    return pick(image[:, _XYZ]) * mask, pick(image[:, _NORMAL]) * mask, valid


def _window(rows: int, cols: int) -> list[tuple[int, int]]:
    """Offsets ``(dr, dc)`` of the match window, row-major: D = (2 rows + 1)(2 cols + 1)."""
    return [(dr, dc) for dr in range(-rows, rows + 1) for dc in range(-cols, cols + 1)]


def _candidates(x: Tensor, rows: int, cols: int) -> Tensor:
    """Channels-last ``(B, h, w, C)`` -> ``(B, h, w, D, C)``: at cell (i, j) the values of cells
    (i + dr, j + dc) over the window, azimuth wrapped, rows beyond the image zero."""
    h = x.shape[1]
    padded = _pad_window(x, rows, cols)
    bands = [padded[:, rows + dr : rows + dr + h].unfold(2, 2 * cols + 1, 1).movedim(-1, -2) for dr in range(-rows, rows + 1)]
    return torch.cat(bands, dim=3)  # a row offset's column offsets at a time: the window's row-major order


def _pad_window(x: Tensor, rows: int, cols: int) -> Tensor:
    """Channels-last ``(B, h, w, C)`` padded for the window: azimuth wrapped, rows with zeros."""
    padded = F.pad(x.permute(0, 3, 1, 2), (cols, cols, 0, 0), mode="circular")
    return F.pad(padded, (0, 0, rows, rows)).permute(0, 2, 3, 1).contiguous()


_BLOCK = 10  # columns of current cells matched as one matrix product


def _block_costs(cur: Tensor, padded: Tensor, rows: int, cols: int) -> Tensor:
    """The correlation's values from channels-last ``cur`` ``(B, h, w, C)`` and ``padded``
    (:func:`_pad_window` of the previous features). Each block of :data:`_BLOCK` current columns
    is multiplied with the ``_BLOCK + 2 cols`` previous columns its windows cover, for each row
    offset, and the window's diagonal band is read out with strides: a twofold excess of
    products, but as matrix products, several times faster than elementwise ones (which write a
    product tensor ``2 cols + 1`` times the size of the features)."""
    b, h, w, c = cur.shape
    k, blocks = 2 * cols + 1, -(-w // _BLOCK)
    extra = blocks * _BLOCK - w  # zero columns to fill the last block, cut off at the end
    cur = F.pad(cur, (0, 0, 0, extra))
    padded = F.pad(padded, (0, 0, 0, extra))
    bands = padded.unfold(1, h, 1).permute(0, 4, 1, 2, 3)  # (B, h, 2 rows + 1, W, C): row offset dr's band
    spans = bands.unfold(3, _BLOCK + 2 * cols, _BLOCK)  # (B, h, R, blocks, C, _BLOCK + 2 cols)
    products = torch.einsum("bhnic,bhrncj->bhnrij", cur.reshape(b, h, blocks, _BLOCK, c), spans)
    s = products.stride()  # (B, h, blocks, R, _BLOCK, _BLOCK + 2 cols): column i's window starts at j = i
    band = products.as_strided((b, h, blocks, _BLOCK, 2 * rows + 1, k), (s[0], s[1], s[2], s[4] + s[5], s[3], s[5]))
    return band.reshape(b, h, blocks * _BLOCK, (2 * rows + 1) * k)[:, :, :w]


class _Correlation(torch.autograd.Function):
    """Feature dot products ``(B, h, w, D)`` of each current cell with its previous candidates,
    channels-last. The forward is a batched matrix product per block of :data:`_BLOCK` columns
    against the block's widened band (:func:`_block_costs`). Autograd through the slices of the
    padded map would fill a zero gradient the size of the map for each; this backward accumulates
    in place."""

    @staticmethod
    def forward(ctx, cur: Tensor, prev: Tensor, rows: int, cols: int) -> Tensor:  # noqa: ANN001
        padded = _pad_window(prev, rows, cols)
        ctx.save_for_backward(cur, padded)
        ctx.rows, ctx.cols = rows, cols
        return _block_costs(cur, padded, rows, cols)

    @staticmethod
    def backward(ctx, grad: Tensor):  # noqa: ANN001, ANN205
        cur, padded = ctx.saved_tensors
        rows, cols = ctx.rows, ctx.cols
        h, w = cur.shape[1:3]
        grad_cur = torch.zeros_like(cur)
        grad_padded = torch.zeros_like(padded)
        for d, (dr, dc) in enumerate(_window(rows, cols)):
            view = (slice(None), slice(rows + dr, rows + dr + h), slice(cols + dc, cols + dc + w))
            g = grad[..., d : d + 1]
            grad_cur.addcmul_(g, padded[view])
            grad_padded[view].addcmul_(g, cur)
        inner = grad_padded[:, rows : rows + h]  # rows padded with zeros: their gradient goes nowhere
        grad_prev = inner[:, :, cols : cols + w].clone()
        grad_prev[:, :, :cols] += inner[:, :, cols + w :]  # the wrapped columns: back to where they came from
        grad_prev[:, :, w - cols :] += inner[:, :, :cols]
        return grad_cur, grad_prev, None, None


def _costs(cur: Tensor, prev: Tensor, rows: int, cols: int) -> Tensor:
    """:class:`_Correlation` of channels-last features ``(B, h, w, C)``."""
    return _Correlation.apply(cur.contiguous(), prev.contiguous(), rows, cols)


def _gauss_newton_step(x: Tensor, point_targets: Tensor, a: Tensor, plane_points: Tensor, plane_normals: Tensor, b: Tensor,
                       ridge: float, prior: Tensor | None = None, motion: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """One step ``(dt, dphi)`` ``(B, 6)`` of ``sum (x - p)^T A (x - p) + b (m . (x - s))^2`` at the
    current points ``x``, and the information matrix ``(B, 6, 6)`` there (translation first).

    ``a``: ``(B, N)`` (``A = a I``) or ``(B, N, 3, 3)``. ``prior``: ``(B, 6)`` information of a
    zero-motion prior, added with the current ``motion`` ``(B, 6)``: what no match shows stays still.

    With ``J = [I, -[x]x]`` (``d x = dt - x cross dphi``) and ``W = A + b m m^T``, the information
    is ``sum J^T W J`` and the gradient ``sum J^T g``, ``g = A (x - p) + b m (m . (x - s))``.
    ``J^T`` applied to a 3-vector ``c`` is ``[c, x cross c]``, so both are sums of cross products:
    no per-point 3 x 3 matrix products, which cost more in their overhead than in arithmetic."""
    outer = b[..., None, None] * plane_normals[..., :, None] * plane_normals[..., None, :]
    plane_r = (plane_normals * (x - plane_points)).sum(-1, keepdim=True)
    if a.ndim == 2:
        W = outer + torch.diag_embed(a[..., None].expand_as(x))
        g = a[..., None] * (x - point_targets)
    else:
        W = outer + a
        g = (a @ (x - point_targets)[..., None])[..., 0]
    g = g + b[..., None] * plane_r * plane_normals
    WJ = torch.cat([W, _cross(x[..., None, :], W)], dim=-1)  # rows of W J: [W_k, x cross W_k], (B, N, 3, 6)
    info = torch.cat([WJ.sum(1), _cross(x[..., :, None], WJ, dim=-2).sum(1)], dim=1)
    grad = torch.cat([g.sum(1), _cross(x, g).sum(1)], dim=-1)
    if prior is not None:
        info = info + torch.diag_embed(prior)
        grad = grad + prior * motion
    scale = info.diagonal(dim1=1, dim2=2).mean(-1).clamp_min(1e-12)
    step = -torch.linalg.solve(info + ridge * scale[:, None, None] * torch.eye(6, dtype=x.dtype, device=x.device), grad)
    return step, info


def _cross(u: Tensor, v: Tensor, dim: int = -1) -> Tensor:
    """``u x v`` along ``dim``, broadcast (``torch.cross`` on an expanded operand runs a slow
    strided loop, and index lists copy: both many times longer here)."""
    u0, u1, u2 = u.unbind(dim)
    v0, v1, v2 = v.unbind(dim)
    return torch.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], dim=dim)


def _apply(step: Tensor, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    dR = so3_exp(step[:, 3:])
    return dR @ R, (dR @ t[..., None])[..., 0] + step[:, :3]


def _matrix(R: Tensor, t: Tensor) -> Tensor:
    T = torch.eye(4, dtype=R.dtype, device=R.device).repeat(R.shape[0], 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T


def _motion_vector(R: Tensor, t: Tensor) -> Tensor:
    """``(t, phi)`` ``(B, 6)`` of the current estimate, for the zero-motion prior."""
    return vector_from_se3(_matrix(R, t))


def gauss_newton(points: Tensor, targets: Tensor, normals: Tensor, a: Tensor, b: Tensor, iterations: int = 3,
                 ridge: float = 1e-6, prior: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The motion ``T`` minimising ``sum (T q - p)^T A (T q - p) + b (R n . (T q - p))^2`` from the
    identity, plus ``xi^T diag(prior) xi`` on the motion's ``xi = (t, phi)`` where ``prior`` is given.

    ``points`` q, ``targets`` p, ``normals`` n (at q, current frame: rotated with the estimate):
    ``(B, N, 3)``; ``a``: ``(B, N)`` (``A = a I``) or ``(B, N, 3, 3)``; ``b``: ``(B, N)``. Solved in
    float64 with a ridge of ``ridge`` times the mean diagonal (a direction nothing constrains stays at
    zero motion). Returns ``T`` ``(B, 4, 4)`` and the information matrix ``(B, 6, 6)`` (translation
    first) of the last step."""
    q, p, n = points.double(), targets.double(), normals.double()
    a, b = a.double(), b.double()
    prior = None if prior is None else prior.double()
    R = torch.eye(3, dtype=q.dtype, device=q.device).expand(q.shape[0], 3, 3)
    t = torch.zeros(q.shape[0], 3, dtype=q.dtype, device=q.device)
    info = torch.zeros(q.shape[0], 6, 6, dtype=q.dtype, device=q.device)
    for _ in range(iterations):
        x = q @ R.transpose(1, 2) + t[:, None]
        motion = None if prior is None else _motion_vector(R, t)
        step, info = _gauss_newton_step(x, p, a, p, n @ R.transpose(1, 2), b, ridge, prior, motion)
        R, t = _apply(step, R, t)
    return _matrix(R, t), info


@dataclass(frozen=True)
class Projection:
    """How a range image maps directions to pixels (:mod:`inaf_batch.geometry.range_image`)."""

    height: int
    width: int
    fov_up_deg: float
    fov_down_deg: float


def _pixel_index(x: Tensor, projection: Projection) -> tuple[Tensor, Tensor]:
    """Flat pixel index ``(B, N)`` of points ``x`` in the image, as the range image bins them, and
    whether they fall inside its vertical field of view."""
    h, w = projection.height, projection.width
    up, down = math.radians(projection.fov_up_deg), math.radians(projection.fov_down_deg)
    r = torch.linalg.vector_norm(x, dim=-1).clamp_min(1e-6)
    u = torch.floor(0.5 * (1.0 - torch.atan2(x[..., 1], x[..., 0]) / math.pi) * w).long() % w
    v = torch.floor((up - torch.asin((x[..., 2] / r).clamp(-1, 1))) / (up - down) * h).long()
    inside = (v >= 0) & (v < h)
    return v.clamp(0, h - 1) * w + u, inside


def refine(points: Tensor, start: Tensor, previous: Tensor, projection: Projection, point_targets: Tensor, a: Tensor, b: Tensor,
           iterations: int = 3, gate: float = 1.0, ridge: float = 1e-6, prior: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Gauss-Newton from ``start`` with the plane terms found where each moved point lands in the
    previous image ``(B, 8, H, W)`` (that pixel's point and normal, within ``gate`` metres), the
    point terms toward the learned matches as before (``a`` as in :func:`gauss_newton`). Surfaces
    pin the motion to the pixel; along what they leave free (a tunnel's axis) the learned matches
    and the prior keep it."""
    q, p = points.double(), point_targets.double()
    a, b = a.double(), b.double()
    prior = None if prior is None else prior.double()
    flat = previous.flatten(2)  # (B, 8, H W): gathered, then widened (only the N pixels the points land on)
    R, t = start[:, :3, :3], start[:, :3, 3]
    info = torch.zeros(q.shape[0], 6, 6, dtype=q.dtype, device=q.device)
    for _ in range(iterations):
        x = q @ R.transpose(1, 2) + t[:, None]
        with torch.no_grad():
            index, inside = _pixel_index(x, projection)
        pixel = torch.gather(flat, 2, index[:, None].expand(-1, flat.shape[1], -1)).transpose(1, 2).double()
        surface, normal = pixel[..., _XYZ], pixel[..., _NORMAL]
        near = inside & (pixel[..., _RANGE] > 0) & (normal.abs().sum(-1) > 0)
        near = near & (torch.linalg.vector_norm(x - surface, dim=-1) < gate)
        motion = None if prior is None else _motion_vector(R, t)
        step, info = _gauss_newton_step(x, p, a, surface, normal, b * near, ridge, prior, motion)
        R, t = _apply(step, R, t)
    return _matrix(R, t), info


def point_information(probs: Tensor, candidates: Tensor, expected: Tensor, a: Tensor, scale: Tensor) -> Tensor:
    """``a s^2 (C + s^2 I)^-1`` ``(B, N, 3, 3)`` float64: the point weight ``a`` ``(B, N)`` over the
    match covariance ``C`` (of ``candidates`` ``(B, N, D, 3)`` under ``probs`` ``(B, N, D)`` about
    their mean ``expected``), softened by the resolution ``s`` (a sharp match keeps ``a I``)."""
    centred = candidates - expected[..., None, :]
    covariance = (centred * probs[..., None]).transpose(-1, -2) @ centred  # float32: its rounding is far below s^2
    s2 = scale.double().square()
    eye = torch.eye(3, dtype=torch.float64, device=covariance.device)
    return a.double()[..., None, None] * s2 * _symmetric_inverse(covariance.double() + s2 * eye)


def _symmetric_inverse(m: Tensor) -> Tensor:
    """Inverses of symmetric positive definite 3 x 3 matrices ``(..., 3, 3)`` by their adjugates
    (a batched LU over thousands of 3 x 3 matrices costs several times more)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 1], m[..., 1, 2], m[..., 2, 2]
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d
    ce, cf, ci = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    return torch.stack([ca, cb, cc, cb, ce, cf, cc, cf, ci], dim=-1).reshape(m.shape) / det[..., None, None]


class RangeFlowEncoder(_Normalized):
    """Stacked pairs ``(B, 16, H, W)`` (previous first, as :func:`stack_pair` makes them) to
    theta_DL ``(B, THETA_DIM)``; :meth:`solve` gives the whole :class:`FlowOutput`.

    ``width``: channels of the first stage (the features have twice as many); ``blocks``: residual
    blocks at the cell resolution; ``search_rows`` / ``search_cols``: the match window in cells
    either side (3 x 4 cells: +-6 rows, +-16 degrees of azimuth at 360 columns). H must be a
    multiple of 2 and W of 4. The input statistics are those of the 16 stacked channels.
    """

    def __init__(self, in_channels: int = 16, out_dim: int = THETA_DIM, width: int = 16, blocks: int = 1,
                 activation: str = "relu", norm: str = "group", search_rows: int = 3, search_cols: int = 4,
                 iterations: int = 3) -> None:
        super().__init__()
        if in_channels != 16 or out_dim != THETA_DIM:
            raise ValueError(f"the flow encoder takes 16 stacked channels and gives {THETA_DIM} values")
        self.in_channels, self.out_dim = in_channels, out_dim
        self.search_rows, self.search_cols, self.iterations = search_rows, search_cols, iterations
        self.projection: Projection | None = None  # set from the range-image settings: enables the refinement
        self._init_stats(in_channels)
        feat = 2 * width
        layers: list[nn.Module] = [CircularConv2d(8, width, 3, stride=(1, 2)), _norm(norm, width), make_activation(activation),
                                   ResidualBlock(width, feat, 2, activation, norm)]
        layers += [ResidualBlock(feat, feat, 1, activation, norm) for _ in range(max(0, blocks - 1))]
        layers.append(nn.Conv2d(feat, feat, 1))
        self.features = nn.Sequential(*layers)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(10.0)))
        # A match's spread over its candidates is how unsure it is, and along which directions: a
        # plain wall's candidates all fit, so its expected point lies anywhere along the wall (and,
        # farther cells spreading wider, ahead of the cell). Each point term is weighed by the
        # inverse of that covariance, softened by a learned resolution, so such a match holds only
        # its wall's normal; and a learned prior keeps at rest what no match shows.
        self.log_match_scale = nn.Parameter(torch.tensor(math.log(0.3)))  # m
        self.log_prior = nn.Parameter(torch.zeros(6))  # information of zero motion, per (t, phi) axis
        self.weight_head = nn.Sequential(nn.Conv2d(feat + 3, 32, 1), make_activation(activation), nn.Conv2d(32, 2, 1))

    def _point_information(self, probs: Tensor, cand_xyz: Tensor, expected: Tensor, a: Tensor) -> Tensor:
        flat = lambda x: x.flatten(1, 2)  # (B, h, w, ...) -> (B, N, ...)  # noqa: E731
        return point_information(flat(probs), flat(cand_xyz), flat(expected), a, self.log_match_scale.exp())

    def describe(self, image: Tensor) -> Tensor:
        """Unit-length features ``(B, F, H/2, W/4)`` of single images ``(B, 8, H, W)``. Both halves of
        the stacked statistics are the same (one set of image statistics), so the first serves."""
        mean = self.input_mean[:8].to(image.dtype)[None, :, None, None]
        std = self.input_std[:8].to(image.dtype)[None, :, None, None]
        return F.normalize(self.features((image - mean) / std), dim=1)

    def sequence(self, images: Tensor) -> FlowOutput:
        """The solves of consecutive pairs of ``images`` ``(K + 1, 8, H, W)``, each image described once."""
        images = images.float()
        features = self.describe(images)
        return self.match(images[:-1], images[1:], features[:-1], features[1:])

    def forward(self, pairs: Tensor) -> Tensor:
        return self.solve(pairs).theta

    def solve(self, pairs: Tensor) -> FlowOutput:
        if pairs.ndim != 4 or pairs.shape[1] != 16:
            raise ValueError(f"RangeFlowEncoder expects (B, 16, H, W), got {tuple(pairs.shape)}")
        height, width = pairs.shape[-2:]
        if height % CELL[0] or width % CELL[1]:
            raise ValueError(f"range images must be a multiple of {CELL} pixels, got {height} x {width}")
        previous, current = pairs[:, :8], pairs[:, 8:]
        return self.match(previous, current, self.describe(previous), self.describe(current))

    def match(self, previous: Tensor, current: Tensor, prev_features: Tensor, cur_features: Tensor) -> FlowOutput:
        """The solve from images and their features (training computes each image's features once)."""
        sr, sc = self.search_rows, self.search_cols
        last = lambda x: x.permute(0, 2, 3, 1).contiguous()  # (B, C, h, w) -> (B, h, w, C)  # noqa: E731
        prev_xyz = cell_points(previous.float())[0]
        cur_xyz, cur_normal, cur_valid = cell_points(current.float())
        cur_xyz, cur_normal = last(cur_xyz), last(cur_normal)
        prev_xyz = last(prev_xyz)
        cand_xyz = _candidates(prev_xyz, sr, sc)  # (B, h, w, D, 3)
        cand_sq = _candidates(prev_xyz.square().sum(-1, keepdim=True), sr, sc)[..., 0]  # (B, h, w, D): |p|^2, 0 where none
        cand_valid = cand_sq > 0  # a return lies at least min_range away
        cost = _costs(last(cur_features), last(prev_features), sr, sc) * self.log_temperature.exp()
        log_probs = torch.log_softmax(torch.where(cand_valid, cost, torch.full_like(cost, _MASKED)), dim=-1)
        probs = log_probs.exp()
        expected = (probs[..., None, :] @ cand_xyz)[..., 0, :]  # (B, h, w, 3)
        spread = (probs * cand_sq).sum(-1) - expected.square().sum(-1)  # E|p|^2 - |E p|^2
        entropy = -(probs * log_probs).sum(-1)
        matched = cur_valid & cand_valid.any(-1)
        stats = torch.stack([probs.amax(-1), entropy, torch.log(spread.clamp_min(0) + 1e-4)], dim=1)
        weights = F.softplus(self.weight_head(torch.cat([cur_features, stats], dim=1))) * matched[:, None]
        w = weights.flatten(2).transpose(1, 2)  # (B, N, 2)
        points, targets = cur_xyz.flatten(1, 2), expected.flatten(1, 2)
        A = self._point_information(probs, cand_xyz, expected, w[..., 0])
        prior = self.log_prior.exp().double().expand(points.shape[0], 6)
        coarse, info = gauss_newton(points, targets, cur_normal.flatten(1, 2), A, w[..., 1], self.iterations, prior=prior)
        T = coarse
        if self.projection is not None:
            T, info = refine(points, coarse, previous.float(), self.projection, targets, A, w[..., 1], self.iterations,
                             prior=prior)
        count = matched.flatten(1).sum(1).clamp_min(1).double()
        theta = torch.cat([
            vector_from_se3(T),
            torch.log(info[:, :3, :3].diagonal(dim1=1, dim2=2) + 1e-6),
            torch.log(info[:, 3:, 3:].diagonal(dim1=1, dim2=2) + 1e-6),
            torch.log(w.sum(1).double() + 1e-6),
            ((entropy * matched).flatten(1).sum(1).double() / count)[:, None],
            (count / matched[0].numel())[:, None],
        ], dim=-1)
        return FlowOutput(T, coarse, theta.float(), probs.flatten(1, 2), cur_xyz.flatten(1, 2), cand_xyz.flatten(1, 2),
                          expected.flatten(1, 2), w, cur_valid.flatten(1))
