"""The flow DL-PE encoder: its Gauss-Newton solve, its cells, its matching, and its loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from inaf_batch.geometry.range_image import RangeImageConfig, project
from inaf_batch.nn.pose import se3_from_vector, vector_from_se3
from inaf_batch.nn.range_flow import (CELL, THETA_DIM, Projection, RangeFlowEncoder, cell_points, gauss_newton,
                                      point_information, refine)
from inaf_batch.train.range_flow import FlowLossConfig, FlowTrainable, flow_loss, match_targets


def _moved(points: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
    return points.double() @ motion[:, :3, :3].transpose(1, 2) + motion[:, None, :3, 3]


def test_gauss_newton_recovers_a_motion_from_exact_matches() -> None:
    torch.manual_seed(0)
    q = torch.randn(2, 400, 3) * 10
    motion = se3_from_vector(torch.tensor([[0.9, 0.05, 0.01, 0.001, 0.002, 0.04], [1.5, -0.1, 0.0, 0.0, -0.01, -0.08]],
                                          dtype=torch.float64))
    p = _moved(q, motion).float()
    n = torch.nn.functional.normalize(torch.randn(2, 400, 3), dim=-1)
    for a, b in ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0)):
        solved, info = gauss_newton(q, p, n, torch.full((2, 400), a), torch.full((2, 400), b), iterations=4)
        assert (solved - motion).abs().max() < 1e-4, (a, b)
        assert torch.linalg.eigvalsh(info).min() > 0


def test_gauss_newton_leaves_an_unconstrained_axis_at_zero_and_says_so() -> None:
    """Plane matches on the walls, floor and ceiling of a straight tunnel along x say nothing about x."""
    torch.manual_seed(1)
    x = torch.rand(600) * 40 - 20
    side = torch.randint(0, 4, (600,))
    y = torch.where(side == 0, 3.0, torch.where(side == 1, -3.0, torch.rand(600) * 6 - 3))
    z = torch.where(side == 2, -1.7, torch.where(side == 3, 3.0, torch.rand(600) * 4.7 - 1.7))
    q = torch.stack([x, y, z], -1)[None]
    normal = torch.zeros_like(q)
    normal[0, side == 0, 1], normal[0, side == 1, 1] = -1.0, 1.0
    normal[0, side == 2, 2], normal[0, side == 3, 2] = 1.0, -1.0
    motion = se3_from_vector(torch.tensor([[1.0, 0.1, 0.02, 0.01, 0.0, 0.0]], dtype=torch.float64))  # a roll: no coupling with x
    p = _moved(q, motion).float()
    solved, info = gauss_newton(q, p, normal, torch.zeros(1, 600), torch.ones(1, 600))
    found = vector_from_se3(solved)[0]
    assert abs(float(found[0])) < 1e-3  # no motion along the axis: nothing showed it
    assert (found[1:] - vector_from_se3(motion)[0, 1:]).abs().max() < 1e-3  # the rest is exact
    assert float(info[0, 0, 0]) < 1e-6 * float(info[0, 1, 1])


def _tunnel_walls(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Points ``(1, n, 3)`` on the two walls of a tunnel along x, and their normals."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, generator=g) * 40 - 20
    left = torch.rand(n, generator=g) < 0.5
    q = torch.stack([x, torch.where(left, 3.0, -3.0), torch.rand(n, generator=g) * 4 - 1.7], -1)[None]
    normal = torch.zeros_like(q)
    normal[0, :, 1] = torch.where(left, -1.0, 1.0)
    return q, normal


def test_a_match_spread_along_a_wall_informs_only_across_it() -> None:
    """Candidates evenly along x: the point term keeps its weight across (y, z) and loses it
    along x; one sure candidate keeps ``a I``."""
    along = torch.zeros(1, 1, 9, 3)
    along[..., 0] = torch.linspace(-2.0, 2.0, 9)
    uniform = torch.full((1, 1, 9), 1 / 9)
    info = point_information(uniform, along, (uniform[..., None] * along).sum(2), torch.full((1, 1), 2.0), torch.tensor(0.3))[0, 0]
    assert float(info[0, 0]) < 0.06 * 2.0 and torch.allclose(info[1:, 1:], 2.0 * torch.eye(2, dtype=info.dtype))
    sure = torch.zeros(1, 1, 9)
    sure[..., 4] = 1.0
    info = point_information(sure, along, along[:, :, 4], torch.full((1, 1), 2.0), torch.tensor(0.3))[0, 0]
    assert torch.allclose(info, 2.0 * torch.eye(3, dtype=info.dtype))


def test_the_adjugate_inverse_agrees_with_lu() -> None:
    from inaf_batch.nn.range_flow import _symmetric_inverse

    g = torch.randn(500, 3, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    spd = g @ g.transpose(1, 2) + 0.01 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(_symmetric_inverse(spd), torch.linalg.inv(spd), rtol=1e-9, atol=1e-9)


def test_unsure_matches_ahead_of_their_cells_do_not_move_a_standing_car() -> None:
    """In a plain tunnel every candidate along the wall fits, and their mean lies ahead: a
    point term taken at face value drives the car forward; weighed by the match's spread, with
    the prior of no motion, it stands."""
    q, normal = _tunnel_walls(800, seed=2)
    ahead = q.clone()
    ahead[..., 0] += 0.5  # the biased expected points, with the car standing
    a, b = torch.full((1, 800), 1.0), torch.full((1, 800), 1.0)
    naive, _ = gauss_newton(q, ahead, normal, a, b)
    assert float(naive[0, 0, 3]) > 0.45
    spread = torch.zeros(1, 800, 3, 3, dtype=torch.float64)
    spread[..., 0, 0] = 9.0  # (3 m)^2 along the wall
    spread[..., 2, 2] = 1.0
    s2 = 0.09
    informed = a.double()[..., None, None] * s2 * torch.linalg.inv(spread + s2 * torch.eye(3, dtype=torch.float64))
    prior = torch.full((1, 6), 200.0)
    solved, _ = gauss_newton(q, ahead, normal, informed, b, prior=prior)
    assert float(solved[0, :3, 3].abs().max()) < 0.03 and float((solved[0, :3, :3] - torch.eye(3)).abs().max()) < 1e-3
    prior_alone, _ = gauss_newton(q, ahead, normal, a, b, prior=prior)  # sure matches outweigh the prior
    assert float(prior_alone[0, 0, 3]) > 0.35


def test_cells_stand_for_their_blocks_first_return() -> None:
    image = torch.zeros(1, 8, 4, 8)
    image[0, 7, 1, 2] = 5.0  # block (0, 0): only its pixel (1, 2) has a return
    image[0, :3, 1, 2] = torch.tensor([1.0, 2.0, 3.0])
    image[0, 7, 2, 4], image[0, 7, 3, 5] = 4.0, 6.0  # block (1, 1): (2, 4) comes first
    image[0, :3, 2, 4], image[0, :3, 3, 5] = torch.tensor([4.0, 0.0, 0.0]), torch.tensor([6.0, 0.0, 0.0])
    xyz, normal, valid = cell_points(image)
    assert xyz.shape == (1, 3, 4 // CELL[0], 8 // CELL[1])
    assert valid.tolist() == [[[True, False], [False, True]]]
    assert xyz[0, :, 0, 0].tolist() == [1.0, 2.0, 3.0] and xyz[0, 0, 1, 1] == 4.0
    assert float(xyz[0, :, 0, 1].abs().sum()) == 0.0


def _scene(n: int = 60_000, seed: int = 0) -> np.ndarray:
    """Points on a ring of walls with a textured height profile, and a ground plane."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-math.pi, math.pi, n)
    radius = 12 + 3 * np.sin(3 * yaw) + np.sin(11 * yaw)
    ground = rng.random(n) < 0.4
    r = np.where(ground, rng.uniform(4, 30, n), radius)
    z = np.where(ground, -1.7, rng.uniform(-1.7, 2.0, n))
    intensity = (0.5 + 0.4 * np.sin(7 * yaw)).astype(np.float32)
    return np.stack([r * np.cos(yaw), r * np.sin(yaw), z, intensity], 1).astype(np.float32)


def test_matching_one_cell_of_yaw_with_ideal_features_solves_that_yaw() -> None:
    """Features that tell every cell apart, the current ones those of the previous image one cell
    of azimuth over: the matches, the window's wrap and the solve's signs line up."""
    config = RangeImageConfig(height=32, width=120)
    points = _scene()
    yaw = 2 * math.pi * CELL[1] / config.width  # one cell of columns
    c, s = math.cos(yaw), math.sin(yaw)
    turned = points.copy()
    turned[:, 0], turned[:, 1] = c * points[:, 0] + s * points[:, 1], -s * points[:, 0] + c * points[:, 1]  # R(-yaw) p
    previous = torch.from_numpy(project(points, config))[None]
    current = torch.from_numpy(project(turned, config))[None]
    encoder = RangeFlowEncoder()
    h, w = config.height // CELL[0], config.width // CELL[1]
    codes = torch.nn.functional.normalize(torch.randn(1, 32, h, w, generator=torch.Generator().manual_seed(0)), dim=1)
    with torch.no_grad():
        encoder.log_temperature.fill_(math.log(50.0))
        out = encoder.match(previous, current, codes, torch.roll(codes, shifts=1, dims=3))  # cur cell j+1 is prev cell j
    found = vector_from_se3(out.relative)[0]
    assert abs(float(found[5]) - yaw) < 0.1 * yaw  # the sensor turned left by yaw
    assert float(found[:5].abs().max()) < 0.05
    assert out.theta.shape == (1, THETA_DIM) and bool(torch.isfinite(out.theta).all())


def test_the_loss_trains_the_matches_of_real_images() -> None:
    """A few steps on one pair of projected images lower the loss and bring the solve closer."""
    torch.manual_seed(0)
    config = RangeImageConfig(height=32, width=120)
    points = _scene(seed=3)
    motion = se3_from_vector(torch.tensor([[0.8, 0.0, 0.0, 0.0, 0.0, 0.03]], dtype=torch.float64))
    R, t = motion[0, :3, :3].numpy(), motion[0, :3, 3].numpy()
    current = points.copy()
    current[:, :3] = ((points[:, :3] - t) @ R).astype(np.float32)  # motion maps current points to previous ones
    images = torch.from_numpy(np.stack([project(points, config), project(current, config)]))[None]
    encoder = RangeFlowEncoder()
    module = FlowTrainable(encoder)
    batch = {"images": images, "target": motion[:, None]}
    out = module(batch)
    truth, _, usable = match_targets(out, motion, FlowLossConfig().near)
    assert usable.float().mean() > 0.3
    assert (truth - _moved(out.points, motion)).abs().max() < 1e-5
    optimiser = torch.optim.Adam(encoder.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss = flow_loss(module(batch), motion)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.7 * losses[0]
    before = vector_from_se3(torch.linalg.solve(motion, out.relative.detach())).abs().sum()
    after = vector_from_se3(torch.linalg.solve(motion, module(batch).relative.detach())).abs().sum()
    assert after < before


def test_the_encoder_refuses_images_off_its_grid() -> None:
    with pytest.raises(ValueError, match="multiple"):
        RangeFlowEncoder().solve(torch.zeros(1, 16, 30, 118))


def test_the_refinement_finds_a_turn_finer_than_a_cell_from_the_surfaces() -> None:
    """A third of a cell of yaw: the coarse matches cannot say it; the planes of the pixels the
    points land on do."""
    config = RangeImageConfig(height=32, width=120)
    points = _scene(seed=5)
    yaw = math.radians(1.0)
    c, s = math.cos(yaw), math.sin(yaw)
    turned = points.copy()
    turned[:, 0], turned[:, 1] = c * points[:, 0] + s * points[:, 1], -s * points[:, 0] + c * points[:, 1]
    previous = torch.from_numpy(project(points, config))[None]
    current = torch.from_numpy(project(turned, config))[None]
    xyz, _, valid = cell_points(current)
    q = xyz.flatten(2).transpose(1, 2)
    a, b = torch.zeros(1, q.shape[1]), valid.flatten(1).float()
    projection = Projection(config.height, config.width, config.fov_up_deg, config.fov_down_deg)
    solved, _ = refine(q, torch.eye(4, dtype=torch.float64)[None], previous, projection, q, a, b, iterations=5)
    found = vector_from_se3(solved)[0]
    assert abs(float(found[5]) - yaw) < 0.1 * yaw
    assert float(found[:2].abs().max()) < 0.05


@pytest.mark.parametrize("width", [9, 23, 30])
def test_the_correlation_and_its_own_backward_agree_with_autograd(width: int) -> None:
    """Forward: each offset's dot products as a plain slice would give them, for an image narrower
    than one block of columns, one ending in a part block, and whole blocks; backward: gradcheck,
    the wrapped columns included (w is small against the window)."""
    from inaf_batch.nn.range_flow import _costs, _window

    torch.manual_seed(0)
    cur = torch.randn(2, 5, width, 4, dtype=torch.float64, requires_grad=True)
    prev = torch.randn(2, 5, width, 4, dtype=torch.float64, requires_grad=True)
    costs = _costs(cur, prev, 2, 3)
    padded = torch.nn.functional.pad(prev.permute(0, 3, 1, 2), (3, 3, 0, 0), mode="circular")
    padded = torch.nn.functional.pad(padded, (0, 0, 2, 2)).permute(0, 2, 3, 1)
    for d, (dr, dc) in enumerate(_window(2, 3)):
        expected = (cur * padded[:, 2 + dr : 2 + dr + 5, 3 + dc : 3 + dc + width]).sum(-1)
        assert torch.allclose(costs[..., d], expected)
    if width == 9:  # the backward does not depend on the blocks: one width suffices (gradcheck is slow)
        assert torch.autograd.gradcheck(lambda a, b: _costs(a, b, 2, 3), (cur, prev))
