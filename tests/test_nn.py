"""inaf_batch.nn: pose maths against the numpy references, module shapes, circular padding,
zero-initialised head, loss values, a short training run and safe checkpoints."""

from __future__ import annotations

import json
import math
import os
import pickle
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

from inaf_batch.errors import InputError
from inaf_batch.geometry import dual_quaternion as npdq
from inaf_batch.geometry import se3 as npse3
from inaf_batch.nn import (
    ACTIVATIONS,
    CircularConv2d,
    DirectFusion,
    IcpQeEncoder,
    LstmHead,
    ModelConfig,
    OdometryNet,
    RangeImageEncoder,
    SingleBranch,
    apply_correction,
    count_parameters,
    dual_quaternion_from_matrix,
    file_sha256,
    load_checkpoint,
    make_activation,
    matrix_from_dual_quaternion,
    pose_errors,
    pose_loss,
    save_checkpoint,
    se3_from_vector,
    so3_exp,
    so3_log,
    vector_from_se3,
)
from inaf_batch.nn.pose import normalize_dual_quaternion



@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one thread is fastest and is not slowed by other work on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def rotvecs(n: int, seed: int = 0, max_angle: float = math.pi - 1e-3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0.0, max_angle, size=(n, 1))


def edge_rotvecs() -> np.ndarray:
    """Angles at the branch boundaries: exactly 0, tiny, series/closed-form switch, near pi, pi."""
    axis = np.array([0.36, -0.48, 0.8])
    angles = [0.0, 1e-12, 1e-7, 1e-3, 9.99e-3, 1.001e-2, 0.5, math.pi - 1.1e-2, math.pi - 9e-3,
              math.pi - 1e-5, math.pi - 1e-9]
    return np.array([a * axis for a in angles] + [[math.pi, 0, 0], [0, -math.pi, 0]])


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed + 1)
    return npse3.make_pose(npse3.so3_exp(rotvecs(n, seed)), rng.normal(scale=5.0, size=(n, 3)))


# --------------------------------------------------------------------------- pose maths


def test_so3_exp_and_log_match_numpy_and_round_trip():
    w = np.concatenate([rotvecs(64), edge_rotvecs()])
    R = so3_exp(torch.from_numpy(w))
    np.testing.assert_allclose(R.numpy(), npse3.so3_exp(w), atol=1e-14)
    back = so3_log(R).numpy()
    # Compare as rotations (at exactly pi, w and -w are both valid logs) and by vector elsewhere.
    np.testing.assert_allclose(npse3.so3_exp(back), npse3.so3_exp(w), atol=1e-12)
    not_pi = np.linalg.norm(w, axis=1) < math.pi - 1e-6
    np.testing.assert_allclose(back[not_pi], w[not_pi], atol=1e-9)
    np.testing.assert_allclose(back, npse3.so3_log(npse3.so3_exp(w)), atol=1e-9)


def test_so3_batched_shapes_and_float32():
    w = torch.from_numpy(np.concatenate([rotvecs(10), edge_rotvecs()[:10]])).float().reshape(2, 2, 5, 3)
    R = so3_exp(w)
    assert R.shape == (2, 2, 5, 3, 3) and R.dtype == torch.float32
    back = so3_log(R)
    assert back.shape == w.shape
    torch.testing.assert_close(so3_exp(back), R, atol=2e-6, rtol=0)


def test_so3_exp_of_zero_is_exact_identity():
    assert torch.equal(so3_exp(torch.zeros(2, 3)), torch.eye(3).expand(2, 3, 3))


def test_so3_gradients_finite_at_zero_and_correct():
    phi = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    so3_log(so3_exp(phi)).sum().backward()
    assert torch.isfinite(phi.grad).all()
    torch.testing.assert_close(phi.grad, torch.ones(3, dtype=torch.float64))  # d log(exp(phi))/dphi = I at 0
    for p in ([1e-8, -2e-8, 3e-9], [1e-3, 2e-3, -1e-3], [0.3, -0.2, 0.5], [1.0, 1.5, -0.4]):
        x = torch.tensor(p, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(so3_exp, (x,))
        assert torch.autograd.gradcheck(lambda v: so3_log(so3_exp(v)), (x,))
    near_pi = torch.tensor([0.0, 0.0, math.pi - 1e-3], dtype=torch.float64, requires_grad=True)
    so3_log(so3_exp(near_pi)).sum().backward()
    assert torch.isfinite(near_pi.grad).all()


def test_se3_vector_round_trip_uses_translation_directly():
    xi = torch.tensor([[1.0, -2.0, 3.0, 0.1, 0.2, -0.3], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    T = se3_from_vector(xi)
    assert T.shape == (2, 4, 4)
    torch.testing.assert_close(T[:, :3, 3], xi[:, :3])  # no V(phi) factor
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(2, 4))
    torch.testing.assert_close(vector_from_se3(T), xi)


def test_apply_correction_zero_returns_base_exactly():
    base = torch.from_numpy(random_poses(6)).reshape(2, 3, 4, 4)
    assert torch.equal(apply_correction(base, torch.zeros(2, 3, 6)), base)
    base32 = base.float()
    assert torch.equal(apply_correction(base32, torch.zeros(2, 3, 6)), base32)
    xi = torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0, 0.2], dtype=torch.float64)
    torch.testing.assert_close(apply_correction(base[0, 0], xi), base[0, 0] @ se3_from_vector(xi))


def test_dual_quaternion_matches_numpy_reference():
    T = random_poses(40)
    # 180-degree rotations and the identity, where the pivot and the sign rule matter.
    T = np.concatenate([T, npse3.make_pose(npse3.so3_exp(edge_rotvecs()), np.ones((13, 3)))])
    ours = dual_quaternion_from_matrix(torch.from_numpy(T)).numpy()
    ref = npdq.from_pose(T)
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    assert (ours[:, 0] >= 0).all()
    np.testing.assert_allclose(matrix_from_dual_quaternion(torch.from_numpy(ref)).numpy(), T, atol=1e-12)
    ours32 = dual_quaternion_from_matrix(torch.from_numpy(T).float().reshape(53, 1, 4, 4))
    assert ours32.shape == (53, 1, 8)


def test_matrix_from_dual_quaternion_normalises_a_perturbed_dq():
    rng = np.random.default_rng(7)
    dq = npdq.from_pose(random_poses(20, seed=3))
    bad = dq * rng.uniform(0.5, 2.0, size=(20, 1)) + rng.normal(scale=0.05, size=dq.shape)
    bad[:5] *= -1.0  # the other sign of the same pose
    n = normalize_dual_quaternion(torch.from_numpy(bad)).numpy()
    np.testing.assert_allclose(np.linalg.norm(n[:, :4], axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(n[:, :4] * n[:, 4:], axis=1), 0.0, atol=1e-14)
    np.testing.assert_allclose(n, npdq.normalize(bad), atol=1e-13)
    T = matrix_from_dual_quaternion(torch.from_numpy(bad)).numpy()
    np.testing.assert_allclose(T, npdq.to_pose(bad), atol=1e-12)
    R = T[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_dual_quaternion_gradient_is_finite():
    T = torch.from_numpy(random_poses(4)).requires_grad_(True)
    matrix_from_dual_quaternion(dual_quaternion_from_matrix(T)).sum().backward()
    assert torch.isfinite(T.grad).all()


# --------------------------------------------------------------------------- encoders


def test_activations_build_and_unknown_is_refused():
    for name in ACTIVATIONS:
        assert isinstance(make_activation(name), torch.nn.Module)
    with pytest.raises(ValueError, match="unknown activation"):
        make_activation("swish")


def test_icp_encoder_shapes_and_input_stats_buffers():
    torch.manual_seed(0)
    enc = IcpQeEncoder(18, out_dim=12, hidden=16, depth=2, activation="elu")
    x = torch.randn(3, 5, 18)
    assert enc(x).shape == (3, 5, 12)
    mean, std = x.reshape(-1, 18).mean(0), x.reshape(-1, 18).std(0)
    std[0] = 0.0  # a constant feature: kept at std 1, not a division by zero
    enc.set_input_stats(mean, std)
    sd = enc.state_dict()
    assert torch.equal(sd["input_mean"], mean) and sd["input_std"][0] == 1.0
    torch.testing.assert_close(enc(mean.expand(2, 18)), enc.net(torch.zeros(2, 18)))
    with pytest.raises(ValueError):
        enc.set_input_stats(torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError):
        enc(torch.zeros(2, 17))


def test_range_encoder_32x360_defaults():
    torch.manual_seed(0)
    enc = RangeImageEncoder().eval()
    with torch.no_grad():
        out = enc(torch.randn(1, 16, 32, 360))
    assert out.shape == (1, 64) and torch.isfinite(out).all()


@pytest.mark.parametrize("hw", [(16, 16), (16, 37), (20, 45), (17, 101)])
def test_range_encoder_any_size(hw):
    torch.manual_seed(0)
    enc = RangeImageEncoder(in_channels=4, out_dim=8, width=8, blocks=3, activation="gelu")
    assert enc(torch.randn(2, 4, *hw)).shape == (2, 8)


def test_range_encoder_batchnorm_and_input_stats():
    enc = RangeImageEncoder(in_channels=4, out_dim=8, width=8, blocks=2, norm="batch")
    enc.set_input_stats([1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 2.0, 2.0])
    assert "input_mean" in enc.state_dict() and enc(torch.randn(2, 4, 16, 32)).shape == (2, 8)
    with pytest.raises(ValueError):
        enc(torch.randn(2, 3, 16, 32))


def test_circular_conv_wraps_in_azimuth_and_zero_pads_elevation():
    torch.manual_seed(0)
    conv = CircularConv2d(1, 1, 3)
    x = torch.randn(1, 1, 6, 10, requires_grad=True)
    y = conv(x)
    assert y.shape == x.shape
    y[..., -1].sum().backward()  # the last column sees column 0 through the wrap
    assert (x.grad[..., 0].abs() > 0).all()
    assert (x.grad[..., 1:-2] == 0).all()
    x.grad = None
    conv(x)[..., 0, :].sum().backward()  # the top row does not see the bottom row
    assert (x.grad[..., -1, :] == 0).all()
    # Reference: explicit wrap by concatenation.
    xw = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)
    ref = torch.nn.functional.conv2d(xw, conv.weight, padding=(1, 0))
    torch.testing.assert_close(conv(x), ref)


def test_range_encoder_is_invariant_to_azimuth_rotation():
    torch.manual_seed(0)
    enc = RangeImageEncoder(in_channels=2, out_dim=6, width=8, blocks=2)  # W stride 2 * 2 * 2 = 8
    x = torch.randn(1, 2, 16, 64)
    with torch.no_grad():
        a, b = enc(x), enc(torch.roll(x, 8, dims=-1))
        c = enc(torch.roll(x, 8, dims=-2))
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)  # the seam is invisible
    assert not torch.allclose(a, c, atol=1e-3)  # elevation is not circular


# --------------------------------------------------------------------------- fusion, head, model


def test_fusions_shapes_and_interface():
    a, b = torch.randn(2, 4, 6), torch.randn(2, 4, 5)
    out = DirectFusion(6, 5, out_dim=7, hidden=9, depth=2, activation="tanh")(a, b)
    assert out.z.shape == (2, 4, 7) and out.weights is None
    with pytest.raises(ValueError):
        DirectFusion(6, 5)(a, None)
    single = SingleBranch(6, 7)
    assert single(a, None).z.shape == (2, 4, 7)
    assert SingleBranch(5, 7)(None, b).z.shape == (2, 4, 7)
    with pytest.raises(ValueError):
        single(a, a)
    with pytest.raises(ValueError):
        single(None, None)


def test_lstm_head_zero_init_bias_and_chunked_state():
    torch.manual_seed(0)
    head = LstmHead(5, hidden=8, layers=2)
    z = torch.randn(2, 6, 5)
    y, (h, _) = head(z)
    assert y.shape == (2, 6, 6) and h.shape == (2, 2, 8) and torch.equal(y, torch.zeros_like(y))
    head.set_output_bias([0.0, 0.0, 1.2, 0.0, 0.01, 0.0])
    assert torch.equal(head(z)[0], torch.tensor([0.0, 0.0, 1.2, 0.0, 0.01, 0.0]).expand(2, 6, 6))
    torch.nn.init.normal_(head.out.weight)
    full, _ = head(z)
    first, state = head(z[:, :3])
    second, _ = head(z[:, 3:], state)
    torch.testing.assert_close(torch.cat([first, second], dim=1), full)


def small_config(**kw) -> ModelConfig:
    base = {"icp_in_dim": 10, "icp_dim": 8, "icp_hidden": 16, "dl_dim": 12, "fusion_dim": 16, "fusion_hidden": 16,
            "lstm_hidden": 16}
    base.update(kw)
    return ModelConfig(**base)


def test_untrained_model_returns_base_exactly():
    torch.manual_seed(0)
    net = OdometryNet(small_config())
    base = torch.from_numpy(random_poses(8)).reshape(2, 4, 4, 4)
    out = net(torch.randn(2, 4, 10), torch.randn(2, 4, 12), base)
    assert out.relative.shape == (2, 4, 4, 4) and out.correction.shape == (2, 4, 6) and out.z.shape == (2, 4, 16)
    assert out.weights is None and out.state[0].shape == (1, 2, 16)
    assert torch.equal(out.relative, base)


def test_model_branches_and_identity_base():
    torch.manual_seed(0)
    dl_only = OdometryNet(small_config(branches=("dl",), fusion="single", base="identity"))
    out = dl_only(None, torch.randn(1, 3, 12), None)
    assert torch.equal(out.relative, torch.eye(4).expand(1, 3, 4, 4))
    icp_only = OdometryNet(small_config(branches=["icp"], fusion="single"))
    assert icp_only(torch.randn(1, 3, 10), None, torch.eye(4).expand(1, 3, 4, 4)).relative.shape == (1, 3, 4, 4)
    with pytest.raises(ValueError):
        icp_only(None, None, torch.eye(4).expand(1, 3, 4, 4))
    with pytest.raises(ValueError, match="base is required"):
        icp_only(torch.randn(1, 3, 10), None, None)
    assert count_parameters(icp_only) < count_parameters(OdometryNet(small_config()))


def test_model_config_json_round_trip_and_validation():
    cfg = small_config(branches=("icp", "dl"), activation="gelu", lstm_layers=2)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert ModelConfig.from_dict(d) == cfg and d["branches"] == ["icp", "dl"]
    assert ModelConfig.from_dict({}) == ModelConfig()
    for bad in ({"branches": ["icp"]}, {"fusion": "single"}, {"branches": ["lidar"], "fusion": "single"},
                {"activation": "swish"}, {"base": "gt"}, {"lstm_hidden": 0}, {"icp_depth": 1.5},
                {"colour": "red"}, {"branches": "icp", "fusion": "single"}):
        with pytest.raises(ValueError):
            ModelConfig.from_dict(bad)


# --------------------------------------------------------------------------- losses and training


def test_pose_loss_hand_computed_and_zero_at_target():
    eye = torch.eye(4, dtype=torch.float64)
    pred = torch.stack([eye.clone(), eye.clone()])
    pred[0, :3, 3] = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64)
    pred[0, :3, :3] = so3_exp(torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64))
    target = torch.stack([eye, eye])
    # MSE = mean(9, 0) + 100 * mean(0.01, 0) = 5; MAE = mean(5, 0) + 10 * mean(0.1, 0) = 3.
    torch.testing.assert_close(pose_loss(pred, target), torch.tensor(0.2 * 3.0 + 0.8 * 5.0, dtype=torch.float64))
    mae_only = pose_loss(pred, target, alpha=0.0, lam=1.0)
    torch.testing.assert_close(mae_only, torch.tensor(2.5 + 0.05, dtype=torch.float64))
    p = target.clone().requires_grad_(True)
    loss = pose_loss(p, target)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.isfinite(p.grad).all()
    dt, ang = pose_errors(pred, target)
    torch.testing.assert_close(dt, torch.tensor([3.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(ang, torch.tensor([0.1, 0.0], dtype=torch.float64))


def test_adam_steps_lower_the_loss_on_a_toy_regression():
    torch.manual_seed(0)
    net = OdometryNet(small_config(branches=("icp",), fusion="single", base="identity", icp_in_dim=4,
                                   icp_hidden=16, lstm_hidden=16))
    feats = torch.randn(4, 5, 4)
    target = se3_from_vector(0.3 * torch.cat([feats[..., :3], feats[..., 1:4]], dim=-1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = pose_loss(net(feats, None, None).relative, target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


# --------------------------------------------------------------------------- checkpoints


def trained_like_net() -> tuple[OdometryNet, RangeImageEncoder, ModelConfig]:
    torch.manual_seed(0)
    cfg = small_config(range_channels=4, range_width=8, range_blocks=1)
    net = OdometryNet(cfg)
    torch.nn.init.normal_(net.head.out.weight, std=0.1)
    net.icp_encoder.set_input_stats(torch.arange(10.0), torch.full((10,), 2.0))
    enc = RangeImageEncoder(cfg.range_channels, cfg.dl_dim, cfg.range_width, cfg.range_blocks)
    return net, enc, cfg


def test_checkpoint_round_trip(tmp_path: Path):
    net, enc, cfg = trained_like_net()
    path = tmp_path / "model.pt"
    digest = save_checkpoint(path, {"net": net, "range": enc}, cfg.to_dict(), {"epoch": 3, "note": "x"})
    assert os.listdir(tmp_path) == ["model.pt"]  # no temporary file left behind
    ck = load_checkpoint(path)
    assert ck.sha256 == digest == file_sha256(path)
    assert ck.meta == {"epoch": 3, "note": "x"} and ModelConfig.from_dict(ck.config) == cfg
    net2 = OdometryNet(ModelConfig.from_dict(ck.config))
    enc2 = RangeImageEncoder(cfg.range_channels, cfg.dl_dim, cfg.range_width, cfg.range_blocks)
    ck.restore({"net": net2, "range": enc2})
    assert torch.equal(net2.icp_encoder.input_mean, torch.arange(10.0))
    x, img, base = torch.randn(1, 3, 10), torch.randn(3, 4, 16, 20), torch.eye(4).expand(1, 3, 4, 4)
    with torch.no_grad():
        a = net(x, enc(img)[None], base)
        b = net2(x, enc2(img)[None], base)
    assert torch.equal(a.relative, b.relative) and not torch.equal(a.relative, base)
    with pytest.raises(ValueError):
        save_checkpoint(path, {"net": net}, {"bad": float("nan")}, {})
    assert load_checkpoint(path).sha256 == digest  # the failed save left the file alone


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def test_unsafe_pickle_is_refused_without_running(tmp_path: Path):
    control = tmp_path / "control_ran"
    pickle.loads(pickle.dumps(_Payload(control)))  # the payload is live under a plain unpickler
    assert control.exists()
    marker = tmp_path / "payload_ran"
    bad = tmp_path / "evil.pt"
    with open(bad, "wb") as f:
        pickle.dump({"format": "inaf-batch-checkpoint", "version": 1, "x": _Payload(marker)}, f, protocol=2)
    with pytest.raises(InputError, match="not a loadable checkpoint"):
        load_checkpoint(bad)
    zipped = tmp_path / "evil_zip.pt"
    torch.save({"format": "inaf-batch-checkpoint", "x": _Payload(marker)}, zipped)
    with pytest.raises(InputError):
        load_checkpoint(zipped)
    assert not marker.exists()


def test_wrong_files_raise_input_error(tmp_path: Path):
    with pytest.raises(InputError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    with pytest.raises(InputError):
        load_checkpoint(text)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else", "state": {}}, other)
    with pytest.raises(InputError, match="not an inaf-batch-checkpoint"):
        load_checkpoint(other)
    torch.save({"format": "inaf-batch-checkpoint", "version": 2}, other)
    with pytest.raises(InputError, match="version"):
        load_checkpoint(other)
    torch.save({"format": "inaf-batch-checkpoint", "version": 1, "config_json": "{", "meta_json": "{}",
                "state": {}}, other)
    with pytest.raises(InputError, match="malformed"):
        load_checkpoint(other)
