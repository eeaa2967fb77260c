"""A trained learned odometry as one file: the model config, the range-image settings it was
trained on, the DL-PE encoder (when the model has the image branch) and the odometry net.

Each pipeline's checkpoint is self-contained; the encoder's own digest (of its tensors, not of
the file) is kept apart, so pipelines sharing one trained encoder share its cached features."""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from inaf_batch.errors import InputError
from inaf_batch.geometry.range_image import RangeImageConfig
from inaf_batch.nn.checkpoint import load_checkpoint, save_checkpoint
from inaf_batch.nn.encoders import RangeImageEncoder
from inaf_batch.nn.range_flow import Projection, RangeFlowEncoder
from inaf_batch.nn.adapt import AdaptResult, OnlineAdapter
from inaf_batch.nn.fusion import InafFusion
from inaf_batch.nn.model import ModelConfig, NetOutput, OdometryNet, build_range_encoder
from inaf_batch.nn.pose import apply_correction
from inaf_batch.nn.threads import one_torch_thread


@dataclass
class LearnedOdometry:
    config: ModelConfig
    net: OdometryNet
    encoder: RangeImageEncoder | RangeFlowEncoder | None = None  # DL-PE, for models with the "dl" branch
    range_image: RangeImageConfig | None = None  # the images the encoder was trained on
    meta: dict[str, Any] = field(default_factory=dict)
    sha256: str = ""  # of the file it was loaded from

    @classmethod
    def create(cls, config: ModelConfig, range_image: RangeImageConfig | None = None) -> "LearnedOdometry":
        has_dl = "dl" in config.branches
        if has_dl and range_image is None:
            raise ValueError("a model with the dl branch needs the range-image settings")
        encoder = build_range_encoder(config) if has_dl else None
        if isinstance(encoder, RangeFlowEncoder):
            assert range_image is not None
            encoder.projection = Projection(range_image.height, range_image.width, range_image.fov_up_deg, range_image.fov_down_deg)
        return cls(config, OdometryNet(config), encoder, range_image if has_dl else None)

    @property
    def encoder_digest(self) -> str | None:
        return None if self.encoder is None else tensor_digest(self.encoder)

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"net": self.net} | ({"encoder": self.encoder} if self.encoder is not None else {})

    def eval(self) -> "LearnedOdometry":
        for module in self.modules().values():
            module.eval()
        return self

    def save(self, path: Path, meta: dict[str, Any]) -> str:
        config = {"model": self.config.to_dict(), "range_image": None if self.range_image is None else vars(self.range_image)}
        return save_checkpoint(path, self.modules(), config, {**meta, "encoder_digest": self.encoder_digest})


def tensor_digest(module: torch.nn.Module) -> str:
    """SHA-256 over a module's state (names, shapes, dtypes, bytes) in key order."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}|{tuple(t.shape)}|{t.dtype}\n".encode())
        digest.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return digest.hexdigest()


def load_learned(path: Path) -> LearnedOdometry:
    """A checkpoint written by ``LearnedOdometry.save``, loaded safely; InputError when it is not one."""
    checkpoint = load_checkpoint(path)
    try:
        config = ModelConfig.from_dict(checkpoint.config["model"])
        image = checkpoint.config.get("range_image")
        model = LearnedOdometry.create(config, RangeImageConfig(**image) if image else None)
        checkpoint.restore(model.modules())
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise InputError(path, f"not an inaf-batch odometry checkpoint ({' '.join(str(err).split())[:160]})") from None
    model.meta, model.sha256 = checkpoint.meta, checkpoint.sha256
    return model.eval()


@dataclass(frozen=True)
class Prediction:
    relative: Any  # (N, 4, 4) float64 numpy
    correction: Any  # (N, 6)
    z: Any  # (N, D) float32
    weights: Any | None  # (N, W) float32 or None


def predict_sequence(model: LearnedOdometry, icp_features: Any | None, dl_features: Any | None, base: Any | None,
                     chunk: int = 256, errors: Any | None = None) -> Prediction:
    """The net over one drive's consecutive pairs (numpy in, numpy out), the LSTM state carried
    from pair to pair; ``chunk`` pairs per call bound the memory, not the result."""
    import numpy as np

    lengths = {len(a) for a in (icp_features, dl_features, base) if a is not None}
    if len(lengths) != 1:
        raise ValueError(f"inputs of different lengths: {sorted(lengths)}")
    n = lengths.pop()
    outputs: list[Any] = []
    state = None

    def part(a: Any | None, start: int, dtype: torch.dtype) -> torch.Tensor | None:
        return None if a is None else torch.as_tensor(np.array(a[start : start + chunk]), dtype=dtype).unsqueeze(0)

    with torch.inference_mode():
        for start in range(0, n, chunk):
            out = model.net(part(icp_features, start, torch.float32), part(dl_features, start, torch.float32),
                            part(base, start, torch.float64) if model.config.base == "icp" else None, state,
                            errors=part(errors, start, torch.float32))
            state = out.state
            outputs.append(out)
    if not outputs:
        empty = np.zeros((0, 4, 4))
        return Prediction(empty, np.zeros((0, 6)), np.zeros((0, model.config.fusion_dim), np.float32), None)
    cat = lambda name: torch.cat([getattr(o, name)[0] for o in outputs]).numpy()  # noqa: E731
    weights = None if outputs[0].weights is None else cat("weights").astype(np.float32)
    return Prediction(cat("relative").astype(np.float64), cat("correction").astype(np.float64), cat("z").astype(np.float32), weights)


def predict_adapting(model: LearnedOdometry, icp_features: Any, dl_features: Any, base: Any, errors: Any,
                     feedback: Iterable[tuple[float, Any]], config: Any) -> tuple[Prediction, dict[str, Any]]:
    """INAF over a drive pair by pair, adapting the gate online: each pair is predicted, the
    gate takes a few steps lowering the alignment error of that prediction (correspondences
    ``(overlap, Correspondences or None)``, the t-th item of ``feedback``, held fixed), and the
    pair is predicted again with the adapted gate, which carries on to the next pairs. The
    trained weights are restored afterwards, so the model object is unchanged. ``feedback`` is
    taken one item per pair, so it may be a stream: a drive's correspondences need not fit in memory.

    The same numbers as running the whole net at every evaluation, for less: what comes before
    the gate is computed once per pair (:class:`_Pair`), a step's tries are evaluated as one
    batch (:meth:`_Pair.relatives_of_gates`), and the pair's prediction is the adapter's own
    evaluation at the gate it kept."""
    import numpy as np

    fusion = model.net.fusion
    if not isinstance(fusion, InafFusion):
        raise ValueError(f"online adaptation needs the inaf fusion, not {model.config.fusion!r}")
    adapter = OnlineAdapter(list(fusion.gate_parameters()), config)
    outputs, results, state = [], [], None
    try:
        for t, (overlap, correspondences) in zip(range(len(base)), feedback, strict=True):
            pair = _Pair.of(model, icp_features, dl_features, base, errors, t)
            out = None
            if correspondences is not None:
                out, result = _adapt_pair(model, adapter, pair, state, overlap, correspondences)
                results.append(result)
            if out is None:  # not adapted: one plain prediction
                with torch.no_grad():
                    out = pair.predict(model, state)
            state = out.state
            outputs.append(out._replace(state=None))  # the state goes on to the next pair only
    finally:
        drift = adapter.drift()
        adapter.reset()
    cat = lambda name: torch.cat([getattr(o, name)[0] for o in outputs]).numpy()  # noqa: E731
    adapted = [r for r in results if not r.skipped]
    summary = {
        "pairs": len(base),
        "adapted": len(adapted),
        "skipped": len(base) - len(adapted),
        "steps_kept": int(sum(r.steps_kept for r in adapted)),
        "mean_energy_before": float(np.mean([r.energy_before for r in adapted])) if adapted else None,
        "mean_energy_after": float(np.mean([r.energy_after for r in adapted])) if adapted else None,
        "final_gate_drift": drift,
    }
    weights = None if outputs[0].weights is None else cat("weights").astype(np.float32)
    prediction = Prediction(cat("relative").astype(np.float64), cat("correction").astype(np.float64), cat("z").astype(np.float32), weights)
    return prediction, summary


@dataclass(frozen=True)
class _Pair:
    """One pair's inputs to the gate and what follows it, as tensors: none depends on the gate,
    so the adaptation's evaluations share them."""

    theta_icp: torch.Tensor  # (1, 1, icp_dim), the ICP-QE encoder's output
    theta_dl: torch.Tensor  # (1, 1, dl_dim)
    errors: torch.Tensor  # (1, 1, error_dim), normalised (e')
    motion: torch.Tensor | None  # (1, 1, 6) INAF's motion gate, when it has one
    base: torch.Tensor  # (1, 1, 4, 4) float64: ICP's motion, or with a motion gate ICP's and DL-PE's mixed by it

    @classmethod
    def of(cls, model: LearnedOdometry, icp_features: Any, dl_features: Any, base: Any, errors: Any, t: int) -> "_Pair":
        import numpy as np

        row = lambda a, dtype: torch.as_tensor(np.array(a[t : t + 1]), dtype=dtype).unsqueeze(0)  # noqa: E731
        icp, dl, pair_base = row(icp_features, torch.float32), row(dl_features, torch.float32), row(base, torch.float64)
        with torch.no_grad(), one_torch_thread():
            theta_icp, theta_dl = model.net.branch_features(icp, dl)
            normalized = model.net.fusion.prepare_errors(theta_icp, theta_dl, row(errors, torch.float32))
            quality = model.net.quality(icp, theta_dl) if model.config.motion_gate else None
            motion = model.net.fusion.motion_share(normalized, quality)
            if motion is not None:  # the motion gate is not adapted: the base it mixes is the pair's own
                pair_base = model.net.motion_base(pair_base, dl, motion)
        return cls(theta_icp, theta_dl, normalized, motion, pair_base)

    def relatives_of_gates(self, model: LearnedOdometry, state: Any, gates: list[list[torch.Tensor]]) -> torch.Tensor:
        """The predicted motion ``(G, 4, 4)`` under each of several values of the gate's
        parameters, in one batched forward: fusion, LSTM step and correction as in :meth:`predict`."""
        with one_torch_thread():
            z = model.net.fusion.fused_features_of_gates(self.theta_icp, self.theta_dl, self.errors, gates)
            batch = None if state is None else tuple(s.expand(s.shape[0], len(gates), s.shape[2]).contiguous() for s in state)
            correction, _ = model.net.head(z, batch)
            return apply_correction(self.base.reshape(1, 1, 4, 4).expand(len(gates), 1, 4, 4), correction)[:, 0]

    def predict(self, model: LearnedOdometry, state: Any) -> NetOutput:
        """``model.net``'s output for this pair with the current gate: the same operations from the gate on."""
        with one_torch_thread():
            fused = model.net.fusion.fuse(self.theta_icp, self.theta_dl, self.errors, self.motion)
            return model.net.head_output(fused, self.base, state)


def _adapt_pair(model: LearnedOdometry, adapter: OnlineAdapter, pair: _Pair, state: Any, overlap: float,
                correspondences: Any) -> tuple[NetOutput | None, AdaptResult]:
    """Adapt the gate on one pair; its prediction with the gate it ends with (None when skipped)."""
    from inaf_batch.nn.losses import alignment_energy_torch, alignment_errors_torch

    fixed = _as_tensors(correspondences)
    seen: list[tuple[NetOutput, torch.Tensor | None]] = []  # each evaluation's output and full gate

    def energy() -> torch.Tensor:
        out = pair.predict(model, state)
        seen.append((_detached(out), model.net.fusion.last_gate))
        with one_torch_thread():  # ~10k correspondences: a second thread made each product 5-10x slower
            return alignment_energy_torch(alignment_errors_torch(out.relative[0, 0], fixed))

    def energies(gates: list[list[torch.Tensor]]) -> list[torch.Tensor]:
        relatives = pair.relatives_of_gates(model, state, gates)
        with one_torch_thread():
            return [alignment_energy_torch(alignment_errors_torch(relative, fixed)) for relative in relatives]

    result = adapter.adapt(energy, overlap, energies)
    if result.skipped:
        return None, result
    out, model.net.fusion.last_gate = seen[result.evaluation]
    return out, result


def _as_tensors(c: Any) -> Any:
    """Correspondences with float64 tensors for arrays, converted once per pair rather than per
    evaluation: ``alignment_errors_torch`` passes them through. Views as ``torch.as_tensor``
    makes them, so the products see the same memory layout."""
    return dataclasses.replace(c, **{f.name: torch.as_tensor(getattr(c, f.name), dtype=torch.float64)
                                     for f in dataclasses.fields(c) if f.name != "overlap"})


def _detached(out: NetOutput) -> NetOutput:
    """``out`` off the autograd graph, which must not reach the next pair through the state."""
    h, c = out.state
    weights = None if out.weights is None else out.weights.detach()
    return NetOutput(out.relative.detach(), out.correction.detach(), out.z.detach(), weights, (h.detach(), c.detach()))
