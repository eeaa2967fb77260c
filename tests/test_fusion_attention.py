"""AttentionFusion and InafFusion, and the model configs that use them."""

from __future__ import annotations

import json

import pytest
import torch

from inaf_batch.nn.fusion import AttentionFusion, FusionOutput, InafFusion
from inaf_batch.nn.model import ModelConfig, OdometryNet, count_parameters

torch.set_num_threads(1)


def small_config(**kw) -> ModelConfig:
    base = {"icp_in_dim": 10, "icp_dim": 8, "icp_hidden": 16, "dl_dim": 12, "fusion_dim": 16, "fusion_hidden": 16,
            "lstm_hidden": 16, "token_dim": 8, "attention_heads": 4, "gate_hidden": 8}
    base.update(kw)
    return ModelConfig(**base)


def log_uniform_errors(*shape: int, low: float = -8.0, high: float = 0.0) -> torch.Tensor:
    return torch.exp(torch.empty(*shape).uniform_(low, high))


# --------------------------------------------------------------------------- attention


@pytest.mark.parametrize("lead", [(3, 5), (4,)])
def test_attention_shapes_and_weights_are_a_distribution(lead):
    torch.manual_seed(0)
    fusion = AttentionFusion(6, 5, out_dim=7, token_dim=8, heads=4, activation="gelu", hidden=9)
    out = fusion(torch.randn(*lead, 6), torch.randn(*lead, 5))
    assert isinstance(out, FusionOutput)
    assert out.z.shape == (*lead, 7) and out.weights is not None and out.weights.shape == (*lead, 2)
    assert (out.weights > 0).all() and (out.weights < 1).all()
    torch.testing.assert_close(out.weights.sum(-1), torch.ones(lead))


def test_attention_rows_match_mha_and_samples_are_independent():
    torch.manual_seed(0)
    fusion = AttentionFusion(6, 5, out_dim=7, token_dim=8, heads=4).eval()
    a, b = torch.randn(2, 3, 6), torch.randn(2, 3, 5)
    out = fusion(a, b)
    one = fusion(a[1, 2], b[1, 2])  # a single (D,) sample gives the same as inside a batch
    torch.testing.assert_close(one.z, out.z[1, 2])
    torch.testing.assert_close(one.weights, out.weights[1, 2])
    assert one.z.shape == (7,) and one.weights.shape == (2,)


def test_attention_refuses_bad_inputs():
    fusion = AttentionFusion(6, 5, token_dim=8, heads=4)
    with pytest.raises(ValueError):
        fusion(torch.randn(2, 6), None)
    with pytest.raises(ValueError):
        fusion(torch.randn(2, 6), torch.randn(3, 5))
    with pytest.raises(ValueError):
        fusion(torch.randn(2, 5), torch.randn(2, 5))
    with pytest.raises(ValueError, match="multiple"):
        AttentionFusion(6, 5, token_dim=10, heads=4)


# --------------------------------------------------------------------------- INAF


@pytest.mark.parametrize("lead", [(3, 5), (4,)])
def test_inaf_shapes_weights_and_last_gate(lead):
    torch.manual_seed(0)
    fusion = InafFusion(6, 5, error_dim=3, out_dim=7, gate_hidden=8, hidden=9)
    errors = log_uniform_errors(*lead, 3)
    out = fusion(torch.randn(*lead, 6), torch.randn(*lead, 5), errors)
    assert out.z.shape == (*lead, 7) and out.weights.shape == (*lead, 2)
    gate = fusion.last_gate
    assert gate is not None and gate.shape == (*lead, 11) and not gate.requires_grad
    torch.testing.assert_close(out.weights[..., 0], gate[..., :6].mean(-1))
    torch.testing.assert_close(out.weights[..., 1], gate[..., 6:].mean(-1))
    torch.testing.assert_close(fusion.gate(errors), gate)  # gate() reads the stats the forward left


def test_inaf_untrained_gate_passes_both_branches():
    torch.manual_seed(0)
    fusion = InafFusion(6, 5, gate_hidden=8)
    errors = log_uniform_errors(50, 3)
    fusion(torch.randn(50, 6), torch.randn(50, 5), errors)  # training mode: sets the statistics
    w = fusion.eval().gate(errors)
    assert (w > 0.8).all() and (w < 1).all()
    torch.testing.assert_close(w.mean(), torch.sigmoid(torch.tensor(3.0)), atol=0.05, rtol=0)


@pytest.mark.parametrize("train", [True, False])
def test_inaf_gate_stays_in_open_interval_for_extreme_errors(train):
    torch.manual_seed(0)
    fusion = InafFusion(6, 5, gate_hidden=8)
    fusion.train()
    fusion(torch.randn(64, 6), torch.randn(64, 5), log_uniform_errors(64, 3))  # ordinary statistics
    with torch.no_grad():  # a gate with large weights, whose logits saturate a plain sigmoid
        for p in fusion.gate_parameters():
            p.mul_(50.0)
    fusion.train(train)
    errors = torch.tensor([[1e-12] * 3, [1e6] * 3, [1e-12, 1e6, 1.0], [0.0, 1e6, 1e-12]])
    out = fusion(torch.randn(4, 6), torch.randn(4, 5), errors)
    w = fusion.last_gate
    assert torch.isfinite(out.z).all() and torch.isfinite(w).all()
    assert (w > 0).all() and (w < 1).all()
    if not train:  # an infinite error is clipped, not a NaN
        fusion(torch.randn(1, 6), torch.randn(1, 5), torch.tensor([[float("inf"), 1.0, 1.0]]))
        assert torch.isfinite(fusion.last_gate).all() and (fusion.last_gate < 1).all()


def test_inaf_running_stats_update_in_train_and_freeze_in_eval():
    torch.manual_seed(0)
    fusion = InafFusion(6, 5, gate_hidden=8, momentum=0.1)
    assert {"error_mean", "error_var", "error_count"} <= set(fusion.state_dict())
    a, b = torch.randn(2, 8, 6), torch.randn(2, 8, 5)
    e1 = log_uniform_errors(2, 8, 3, low=-6.0, high=-2.0)
    fusion.train()
    fusion(a, b, e1)
    log1 = torch.log(e1 + 1e-9).reshape(-1, 3)
    # The first batch sets the statistics (no drift from the initial 0 / 1).
    torch.testing.assert_close(fusion.error_mean, log1.mean(0))
    torch.testing.assert_close(fusion.error_var, log1.var(0))
    assert int(fusion.error_count) == 1
    e2 = log_uniform_errors(2, 8, 3, low=0.0, high=2.0)
    fusion(a, b, e2)
    log2 = torch.log(e2 + 1e-9).reshape(-1, 3)
    torch.testing.assert_close(fusion.error_mean, 0.5 * (log1.mean(0) + log2.mean(0)))  # m = max(0.1, 1/2)
    assert int(fusion.error_count) == 2
    for _ in range(20):
        fusion(a, b, e2)
    m = fusion.error_mean.clone()
    fusion(a, b, e1)  # past the warm-up, the momentum applies
    torch.testing.assert_close(fusion.error_mean, 0.9 * m + 0.1 * log1.mean(0))

    frozen = {k: v.clone() for k, v in fusion.state_dict().items() if k.startswith("error_")}
    fusion.eval()
    with torch.no_grad():
        z1 = fusion(a, b, e1).z
        fusion(a, b, e2 * 1e3)
        z2 = fusion(a, b, e1).z
    for k, v in frozen.items():
        assert torch.equal(getattr(fusion, k), v), k
    assert torch.equal(z1, z2)
    with pytest.raises(ValueError, match="non-finite"):
        fusion.train()(a, b, torch.full((2, 8, 3), float("nan")))
    assert torch.equal(fusion.error_mean, frozen["error_mean"])


def test_inaf_gated_out_branch_has_no_influence():
    torch.manual_seed(0)
    fusion = InafFusion(6, 5, gate_hidden=8).eval()
    with torch.no_grad():
        fusion.gate_net[-1].bias[6:] = -50.0  # close the DL half of the gate
    theta_icp, errors = torch.randn(3, 4, 6), log_uniform_errors(3, 4, 3)
    with torch.no_grad():
        z1 = fusion(theta_icp, torch.randn(3, 4, 5), errors).z
        w = fusion.last_gate
        z2 = fusion(theta_icp, 100.0 * torch.randn(3, 4, 5), errors).z
        z3 = fusion(theta_icp + 1.0, torch.randn(3, 4, 5), errors).z
    assert (w[..., 6:] < 1e-5).all() and (w[..., :6] > 0.5).all()
    torch.testing.assert_close(z1, z2, atol=1e-3, rtol=0)
    assert not torch.allclose(z1, z3, atol=1e-2)  # the ICP branch still matters


def test_inaf_gate_parameters_are_exactly_the_gate_network():
    fusion = InafFusion(6, 5, error_dim=3, gate_hidden=8)
    gate = fusion.gate_parameters()
    assert [id(p) for p in gate] == [id(p) for p in fusion.gate_net.parameters()]
    assert sum(p.numel() for p in gate) == (3 * 8 + 8) + (8 * 11 + 11)
    rest = {id(p) for p in fusion.net.parameters()}
    assert rest.isdisjoint(id(p) for p in gate)
    assert {id(p) for p in fusion.parameters()} == rest | {id(p) for p in gate}
    # Only f gets gradients from a loss when the rest is frozen (the online adaptation's case).
    for p in fusion.net.parameters():
        p.requires_grad_(False)
    fusion.eval()
    fusion(torch.randn(2, 6), torch.randn(2, 5), log_uniform_errors(2, 3)).z.sum().backward()
    assert all(p.grad is not None for p in gate)


def test_inaf_refuses_missing_or_mismatched_errors():
    fusion = InafFusion(6, 5, error_dim=3)
    a, b = torch.randn(2, 4, 6), torch.randn(2, 4, 5)
    with pytest.raises(ValueError, match="errors"):
        fusion(a, b)
    with pytest.raises(ValueError, match="errors"):
        fusion(a, b, None)
    with pytest.raises(ValueError):
        fusion(a, b, torch.ones(2, 4, 2))
    with pytest.raises(ValueError):
        fusion(a, b, torch.ones(2, 3, 3))
    with pytest.raises(ValueError):
        fusion(a, None, torch.ones(2, 4, 3))


# --------------------------------------------------------------------------- model


@pytest.mark.parametrize("fusion", ["attention", "inaf"])
def test_model_with_new_fusions_builds_runs_and_round_trips(fusion):
    torch.manual_seed(0)
    cfg = small_config(fusion=fusion)
    net = OdometryNet(cfg)
    x, d, e = torch.randn(2, 3, 10), torch.randn(2, 3, 12), log_uniform_errors(2, 3, 3)
    base = torch.eye(4).expand(2, 3, 4, 4)
    out = net(x, d, base, errors=e)
    assert out.relative.shape == (2, 3, 4, 4) and out.z.shape == (2, 3, 16) and out.weights.shape == (2, 3, 2)
    assert torch.equal(out.relative, base)  # the zero-initialised head still returns the base
    d2 = json.loads(json.dumps(cfg.to_dict()))
    assert ModelConfig.from_dict(d2) == cfg
    net2 = OdometryNet(ModelConfig.from_dict(d2))
    net2.load_state_dict(net.state_dict())
    torch.nn.init.normal_(net.head.out.weight, std=0.1)
    net2.load_state_dict(net.state_dict())
    net.eval(), net2.eval()
    with torch.no_grad():
        assert torch.equal(net(x, d, base, errors=e).relative, net2(x, d, base, errors=e).relative)
    if fusion == "inaf":
        with pytest.raises(ValueError, match="errors"):
            net(x, d, base)
    else:
        assert torch.equal(net(x, d, base, errors=e).z, net(x, d, base).z)  # ignored


def test_direct_model_ignores_errors_and_old_configs_still_load():
    torch.manual_seed(0)
    old = {"branches": ["icp", "dl"], "icp_in_dim": 10, "icp_dim": 8, "icp_hidden": 16, "icp_depth": 2, "dl_dim": 12,
           "range_channels": 16, "range_width": 32, "range_blocks": 3, "fusion": "direct", "fusion_dim": 16,
           "fusion_hidden": 16, "fusion_depth": 1, "activation": "relu", "lstm_hidden": 16, "lstm_layers": 1,
           "base": "icp"}
    cfg = ModelConfig.from_dict(old)
    assert (cfg.attention_heads, cfg.token_dim, cfg.gate_hidden, cfg.error_dim) == (4, 64, 32, 3)
    net = OdometryNet(cfg)
    x, d, base = torch.randn(1, 3, 10), torch.randn(1, 3, 12), torch.eye(4).expand(1, 3, 4, 4)
    assert torch.equal(net(x, d, base).z, net(x, d, base, errors=torch.ones(1, 3, 3)).z)
    assert ModelConfig.from_dict({}) == ModelConfig()


def test_new_fusion_configs_are_validated():
    for bad in ({"fusion": "attention", "branches": ["icp"]}, {"fusion": "inaf", "branches": ["dl"]},
                {"fusion": "gated"}, {"fusion": "attention", "token_dim": 10, "attention_heads": 4},
                {"error_dim": 0}, {"gate_hidden": 1.5}):
        with pytest.raises(ValueError):
            ModelConfig.from_dict(bad)
    ModelConfig.from_dict({"fusion": "direct", "token_dim": 10})  # only the attention fusion needs the multiple


def test_parameter_counts_of_the_fusions():
    cfg = ModelConfig()
    counts = {f: count_parameters(OdometryNet(ModelConfig.from_dict({**cfg.to_dict(), "fusion": f})).fusion)
              for f in ("direct", "attention", "inaf")}
    # Defaults: icp 64, dl 64, z 128, hidden 128, token 64, 4 heads, gate 3 -> 32 -> 128.
    assert counts["direct"] == (128 * 128 + 128) + (128 * 128 + 128)
    assert counts["inaf"] == counts["direct"] + (3 * 32 + 32) + (32 * 128 + 128)
    tokens = 2 * (64 * 64 + 64) + 2 * 64
    mha = 3 * 64 * 64 + 3 * 64 + 64 * 64 + 64
    assert counts["attention"] == tokens + mha + 2 * 64 + counts["direct"]


# --------------------------------------------------------------------------- online adaptation


def _adapting_drive(n: int = 12, m: int = 40, motion_gate: bool = False):
    """A small INAF model whose head reacts to the gate, and n pairs with synthetic feedback."""
    import numpy as np

    from inaf_batch.nn.bundle import LearnedOdometry
    from inaf_batch.registration.alignment import Correspondences

    torch.manual_seed(0)
    gated = {"range_encoder": "flow", "dl_dim": 16, "icp_in_dim": 18, "motion_gate": True}
    cfg = small_config(fusion="inaf", **(gated if motion_gate else {}))
    model = LearnedOdometry(cfg, OdometryNet(cfg)).eval()
    with torch.no_grad():
        model.net.head.out.weight.normal_(0.0, 0.3)
    rng = np.random.default_rng(0)
    base = np.tile(np.eye(4), (n, 1, 1))
    base[:, 0, 3] = 1.0 + 0.05 * rng.normal(size=n)
    normals = rng.normal(size=(m, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    feedback = []
    for t in range(n):
        source = rng.normal(size=(m, 3)) * 5
        target = source + np.array([1.0, 0.0, 0.0]) + 0.01 * rng.normal(size=(m, 3))
        pairs = Correspondences(source, target, normals, normals, 0.9)
        feedback.append((0.9, pairs) if t % 5 else ((0.2, pairs) if t == 5 else (0.0, None)))
    icp = rng.normal(size=(n, cfg.icp_in_dim)).astype(np.float32)
    dl = rng.normal(size=(n, cfg.dl_dim)).astype(np.float32)
    dl[:, :6] *= 0.05  # the flow encoder's first six are its motion, which the motion gate mixes in
    errors = np.exp(rng.uniform(-8, 0, size=(n, 3))).astype(np.float32)
    return model, icp, dl, base, errors, feedback


def _adapting_reference(model, icp, dl, base, errors, feedback, config):
    """The adaptation run plainly: the whole net at every evaluation, then once more for the output."""
    from inaf_batch.nn.adapt import OnlineAdapter
    from inaf_batch.nn.losses import alignment_energy_torch, alignment_errors_torch

    adapter = OnlineAdapter(model.net.fusion.gate_parameters(), config)
    row = lambda a, t, dtype: torch.as_tensor(a[t : t + 1], dtype=dtype).unsqueeze(0)  # noqa: E731
    outputs, results, state = [], [], None
    for t in range(len(base)):
        args = (row(icp, t, torch.float32), row(dl, t, torch.float32), row(base, t, torch.float64))
        e = row(errors, t, torch.float32)
        overlap, pairs = feedback[t]

        def energy(args=args, e=e, pairs=pairs, state=state) -> torch.Tensor:
            return alignment_energy_torch(alignment_errors_torch(model.net(*args, state, errors=e).relative[0, 0], pairs))

        if pairs is not None:
            results.append(adapter.adapt(energy, overlap))
            if results[-1].steps_kept:  # the energy the adapter kept is that of the gate it ends with
                assert results[-1].energy_after == float(energy().detach())
        with torch.no_grad():
            out = model.net(*args, state, errors=e)
        state = out.state
        outputs.append(out)
    adapter.reset()
    return outputs, results


@pytest.mark.parametrize("motion_gate", [False, True])
def test_predict_adapting_matches_the_whole_net_at_every_evaluation_bit_for_bit(motion_gate: bool):
    """Computing the gate's inputs once per pair, evaluating a step's tries as one batch and
    reusing the adapter's evaluation as the pair's prediction changes nothing: the same bits as
    running the whole net for each try in turn (with INAF's motion gate too, which mixes DL-PE's
    motion into the base)."""
    import numpy as np

    from inaf_batch.nn.adapt import AdaptConfig
    from inaf_batch.nn.bundle import predict_adapting

    model, icp, dl, base, errors, feedback = _adapting_drive(motion_gate=motion_gate)
    trained = [p.detach().clone() for p in model.net.fusion.gate_parameters()]
    config = AdaptConfig(steps=3, step=1.0, max_drift=5.0, pull=0.0)  # kept, halved and failed steps, all three
    prediction, summary = predict_adapting(model, icp, dl, base, errors, feedback, config)
    assert all(torch.equal(p, q) for p, q in zip(model.net.fusion.gate_parameters(), trained))  # restored
    outputs, results = _adapting_reference(model, icp, dl, base, errors, feedback, config)
    adapted = [r for r in results if not r.skipped]
    assert summary["adapted"] == len(adapted) < len(base) and summary["steps_kept"] == sum(r.steps_kept for r in adapted) > 0
    assert summary["mean_energy_after"] == float(np.mean([r.energy_after for r in adapted]))
    for name in ("relative", "correction", "z", "weights"):
        expected = torch.cat([getattr(o, name)[0] for o in outputs]).numpy()
        assert np.array_equal(getattr(prediction, name), expected.astype(getattr(prediction, name).dtype)), name


def test_batched_tries_keep_the_same_steps_in_fewer_calls():
    """The adapter with ``energies`` (a failed full step's halvings in one call) keeps the same
    steps, ends at the same gate with the same energies as trying one at a time, and calls
    ``energy()`` less."""
    from inaf_batch.nn.adapt import AdaptConfig, OnlineAdapter

    target = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    config = AdaptConfig(steps=3, step=1.0, max_drift=2.0, pull=0.1, halvings=4)  # the first tries overshoot

    def adapted(batched: bool):
        gate = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
        adapter, calls, batches = OnlineAdapter([gate], config), [], []

        def energy() -> torch.Tensor:
            calls.append(1)
            return ((gate - target) ** 2).sum()

        def energies(tries):
            batches.append(len(tries))
            return [((values[0] - target) ** 2).sum() for values in tries]

        result = adapter.adapt(energy, overlap=1.0, energies=energies if batched else None)
        return result, gate.detach().clone(), len(calls), batches

    one, gate_one, calls_one, _ = adapted(False)
    batch, gate_batch, calls_batch, batches = adapted(True)
    assert one.steps_kept == batch.steps_kept > 0 and one.energy_before == batch.energy_before
    assert one.energy_after == batch.energy_after < one.energy_before and torch.equal(gate_one, gate_batch)
    assert batches and set(batches) == {config.halvings} and calls_batch < calls_one  # the full step alone, then the halvings at once


def test_fused_features_of_gates_are_fuse_under_each_gate():
    """One batched forward over several values of the gate's parameters gives, for each, what
    fuse gives with those values loaded."""
    model, icp, dl, _, errors, _ = _adapting_drive()
    fusion = model.net.fusion
    theta_icp, theta_dl = model.net.branch_features(torch.from_numpy(icp[:1])[None], torch.from_numpy(dl[:1])[None])
    normalized = fusion.normalize_errors(torch.from_numpy(errors[:1])[None])
    trained = [p.detach().clone() for p in fusion.gate_parameters()]
    g = torch.Generator().manual_seed(3)
    gates = [[p + 0.3 * torch.randn(p.shape, generator=g) for p in trained] for _ in range(4)]
    with torch.no_grad():
        together = fusion.fused_features_of_gates(theta_icp, theta_dl, normalized, gates)
        assert together.shape == (4, 1, fusion.out_dim)
        for k, values in enumerate(gates):
            for p, v in zip(fusion.gate_parameters(), values):
                p.copy_(v)
            torch.testing.assert_close(together[k], fusion.fuse(theta_icp, theta_dl, normalized).z[0], rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------- INAF's motion gate


def _gated_net(seed: int = 0) -> OdometryNet:
    torch.manual_seed(seed)
    return OdometryNet(small_config(fusion="inaf", range_encoder="flow", dl_dim=16, icp_in_dim=18, motion_gate=True))


def _motion_pair(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ICP's motions ``(1, n, 4, 4)``, DL-PE features ``(1, n, 16)`` (their motion first) and errors."""
    from inaf_batch.nn.pose import se3_from_vector

    g = torch.Generator().manual_seed(seed)
    icp = se3_from_vector(0.1 * torch.randn(1, n, 6, generator=g, dtype=torch.float64))
    dl = torch.randn(1, n, 16, generator=g)
    dl[..., :6] *= 0.1
    return icp, dl, torch.rand(1, n, 3, generator=g)


def test_the_motion_gate_mixes_icp_and_dl_pe_axis_by_axis():
    """With the gate saturated to DL-PE on the forward axis and to ICP elsewhere, and a head that
    adds nothing, the motion is DL-PE's forward step and ICP's lateral, vertical and rotation."""
    from inaf_batch.nn.pose import vector_from_se3

    net = _gated_net()
    with torch.no_grad():
        last = net.fusion.motion_net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([-30.0, 30.0, 30.0, 30.0, 30.0, 30.0]))
        net.head.out.weight.zero_()
        net.head.out.bias.zero_()
    icp, dl, errors = _motion_pair(5)
    out = net(torch.randn(1, 5, 18), dl, icp, errors=errors)
    xi, xi_icp = vector_from_se3(out.relative), vector_from_se3(icp)
    torch.testing.assert_close(xi[..., 0], dl[..., 0].double(), atol=1e-6, rtol=0)
    torch.testing.assert_close(xi[..., 1:], xi_icp[..., 1:], atol=1e-6, rtol=0)
    assert out.weights.shape == (1, 5, 8)  # both branches' mean gates, then ICP's share per axis
    assert out.weights[..., 2].max() < 2e-6 and out.weights[..., 3:].min() > 1 - 2e-6  # squashed into (0, 1)


def test_the_motion_gate_reads_quality_not_motion_and_is_refused_where_it_cannot_work():
    """It reads ICP's fitness to eigenvalues and DL-PE's values after its motion: changing either
    motion leaves it as it was."""
    net = _gated_net()
    icp, dl, errors = _motion_pair(4)
    features = torch.randn(1, 4, 18)
    moved_features, moved_dl = features.clone(), dl.clone()
    moved_features[..., :8] += 1.0  # ICP's dual quaternion
    moved_dl[..., :6] += 1.0  # DL-PE's motion
    share = net(features, dl, icp, errors=errors).weights[..., 2:]
    assert torch.equal(share, net(moved_features, moved_dl, icp, errors=errors).weights[..., 2:])
    moved_features[..., 11] += 1.0  # an eigenvalue
    assert not torch.equal(share, net(moved_features, moved_dl, icp, errors=errors).weights[..., 2:])
    with pytest.raises(ValueError, match="motion_gate"):
        small_config(fusion="attention", range_encoder="flow", dl_dim=16, icp_in_dim=18, motion_gate=True)
    with pytest.raises(ValueError, match="motion_gate"):
        small_config(fusion="inaf", dl_dim=64, icp_in_dim=18, motion_gate=True)  # the CNN has no motion to mix


def test_the_motion_gate_is_left_out_of_the_online_adaptation():
    """The alignment error cannot see along a degenerate axis, and ICP's own motion minimises it:
    adapting the motion gate would pull it back to ICP. The adapter gets the feature gate only."""
    net = _gated_net()
    adapted = {id(p) for p in net.fusion.gate_parameters()}
    assert adapted == {id(p) for p in net.fusion.gate_net.parameters()}
    assert not adapted & {id(p) for p in net.fusion.motion_net.parameters()}


def test_the_motion_gate_learns_to_leave_icp_along_its_degenerate_axis_only():
    """Pairs where ICP's features flag a degenerate geometry and its forward motion stalls (a
    tunnel), others where ICP is exact; DL-PE is noisy everywhere. Trained with the head frozen
    at zero, the gate turns to DL-PE forward in the tunnel alone, and keeps ICP laterally."""
    from inaf_batch.nn.pose import se3_from_vector, vector_from_se3

    net = _gated_net(1)
    net.head.requires_grad_(False)
    with torch.no_grad():
        net.head.out.weight.zero_()
        net.head.out.bias.zero_()
    g = torch.Generator().manual_seed(2)
    n = 64
    tunnel = torch.arange(n) % 2 == 1
    truth = torch.zeros(n, 6, dtype=torch.float64)
    truth[:, 0] = 0.5 + torch.rand(n, generator=g, dtype=torch.float64)
    truth[:, 1] = 0.05 * torch.randn(n, generator=g, dtype=torch.float64)
    icp_xi = truth.clone()
    icp_xi[tunnel, 0] *= 0.1  # stalls along the axis
    features = torch.randn(n, 18, generator=g)
    features[:, 11] = torch.where(tunnel, -3.0, 3.0)  # the smallest eigenvalue of its normal matrix
    dl = torch.randn(n, 16, generator=g)
    dl[:, :6] = (truth + 0.05 * torch.randn(n, 6, generator=g, dtype=torch.float64)).float()
    errors = torch.rand(n, 1, 3, generator=g)
    optimiser = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(300):
        out = net(features[:, None], dl[:, None], se3_from_vector(icp_xi)[:, None], errors=errors)
        loss = (vector_from_se3(out.relative)[:, 0] - truth).square().sum(-1).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    share = out.weights[:, 0, 2:].detach()
    assert share[tunnel, 0].median() < 0.1 < 0.8 < share[~tunnel, 0].median()  # forward: DL-PE in the tunnel, ICP outside
    assert share[tunnel, 1].median() > 0.5  # lateral: ICP's, which is exact there too


def test_the_base_loss_makes_the_gate_choose_while_the_head_trains_too():
    """``base_weight`` adds exactly that many times the loss on the gate's mix of the branches,
    before the head's correction; trained so, with the head training alongside, the gate takes
    DL-PE forward in the tunnel and keeps ICP elsewhere."""
    from inaf_batch.nn.bundle import LearnedOdometry
    from inaf_batch.nn.model import mixed_motion
    from inaf_batch.nn.pose import se3_from_vector
    from inaf_batch.train.odometry import RecipeConfig, Trainable, make_loss

    g = torch.Generator().manual_seed(3)
    b, t = 16, 4
    tunnel = (torch.arange(b) % 2 == 1)[:, None].expand(b, t)
    truth = torch.zeros(b, t, 6, dtype=torch.float64)
    truth[..., 0] = 0.5 + torch.rand(b, t, generator=g, dtype=torch.float64)
    truth[..., 1] = 0.05 * torch.randn(b, t, generator=g, dtype=torch.float64)
    icp_xi = truth.clone()
    icp_xi[..., 0] = torch.where(tunnel, 0.1 * truth[..., 0], truth[..., 0])  # stalls along the axis
    features = torch.randn(b, t, 18, generator=g)
    features[..., 11] = torch.where(tunnel, -3.0, 3.0)  # the smallest eigenvalue of its normal matrix
    dl = torch.randn(b, t, 16, generator=g)
    dl[..., :6] = (truth + 0.05 * torch.randn(b, t, 6, generator=g, dtype=torch.float64)).float()
    batch = {"icp": features, "base": se3_from_vector(icp_xi), "target": se3_from_vector(truth), "dl": dl,
             "errors": torch.rand(b, t, 3, generator=g)}

    net = _gated_net(1)
    module = Trainable(LearnedOdometry(net.config, net), train_encoder=False)
    plain, with_base = make_loss(RecipeConfig()), make_loss(RecipeConfig(base_weight=0.5))
    share = module.outputs(batch).weights[..., 2:]
    mixed = mixed_motion(batch["base"], dl[..., :6], share)
    torch.testing.assert_close(with_base(module, batch) - plain(module, batch),
                               0.5 * plain(lambda _: mixed, {"target": batch["target"]}))

    loss = make_loss(RecipeConfig(base_weight=1.0))
    optimiser = torch.optim.Adam(module.parameters(), lr=1e-2)
    for _ in range(300):
        optimiser.zero_grad()
        loss(module, batch).backward()
        optimiser.step()
    share = module.outputs(batch).weights[..., 2:].detach()
    assert share[tunnel][:, 0].median() < 0.1 < 0.8 < share[~tunnel][:, 0].median()
    assert share[tunnel][:, 1].median() > 0.5  # lateral: ICP's, exact there too
