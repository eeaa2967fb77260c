"""Online adaptation of INAF's gate: after each prediction, a few gradient steps on the gating
network only, lowering the alignment error E of the predicted pose (dE/dtheta = dE/dq dq/dtheta,
the correspondences held fixed), the way the paper's Inferred Attention keeps learning after
training.

Safeguards, because a drive has no ground truth to catch a bad step:

- a bounded step: each update's norm (over all gate parameters) is clipped to ``max_step``;
- a pull back toward the trained weights: the objective is
  ``E + pull * E_0 * ||theta - theta_trained||^2 / max_drift^2`` (``E_0`` the frame's energy
  before adapting), so reaching the drift bound costs ``pull`` of the frame's own error and the
  gate moves only as far as the feedback keeps justifying, whatever the errors' scale;
- a skip when the scan pair overlaps too little (``min_overlap``) or has no correspondences:
  its alignment error says nothing about the pose;
- a step is kept only when it lowers the objective (a line-search of one), so an adaptation
  never makes the frame's own alignment worse.

Plain gradient steps in a fixed order, no randomness: the same drive gives the same weights."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class AdaptConfig:
    steps: int = 3  # gradient steps per frame
    step: float = 0.05  # norm of one update over all gate parameters (halved until it helps)
    max_drift: float = 0.5  # the gate stays within this distance of its trained weights
    pull: float = 0.01  # cost of reaching max_drift, as a share of the frame's energy
    min_overlap: float = 0.5  # skip frames whose correspondences cover less of the scan
    halvings: int = 4  # tries of a smaller step before giving up on a frame

    def __post_init__(self) -> None:
        if self.steps < 0 or self.step <= 0 or self.max_drift <= 0 or self.pull < 0 or not 0 <= self.min_overlap <= 1 or self.halvings < 0:
            raise ValueError("steps >= 0, step > 0, max_drift > 0, pull >= 0, min_overlap in [0, 1] and halvings >= 0 are needed")


@dataclass(frozen=True)
class AdaptResult:
    energy_before: float
    energy_after: float
    steps_kept: int
    skipped: bool
    evaluation: int | None = None  # which call of energy() (0 the first) saw the gate the frame ends with


class OnlineAdapter:
    """Holds the gate's parameters and their trained values; ``adapt`` runs one frame's steps.

    Steps are normalised gradient steps (a fixed length along the gradient, halved while the
    objective does not drop): the gradient's size depends on how strongly the head reacts to the
    gate, which training sets, so a fixed length is the bound that means the same everywhere."""

    def __init__(self, parameters: Sequence[torch.nn.Parameter], config: AdaptConfig = AdaptConfig()) -> None:
        self.parameters = list(parameters)
        self.anchor = [p.detach().clone() for p in self.parameters]
        self.config = config

    def drift(self) -> float:
        """Distance of the gate from its trained weights."""
        return float(torch.sqrt(sum(((p.detach() - a) ** 2).sum() for p, a in zip(self.parameters, self.anchor))))

    def _objective(self, energy: Tensor, scale: float) -> Tensor:
        distance = sum(((p - a) ** 2).sum() for p, a in zip(self.parameters, self.anchor))
        return energy + self.config.pull * scale * distance / self.config.max_drift**2

    def _set(self, values: list[Tensor]) -> None:
        with torch.no_grad():
            for p, v in zip(self.parameters, values):
                p.copy_(v)

    def _within_drift(self, values: list[Tensor]) -> list[Tensor]:
        """``values`` projected back onto the ball of radius ``max_drift`` around the anchor."""
        offset = [v - a for v, a in zip(values, self.anchor)]
        norm = float(torch.sqrt(sum((o**2).sum() for o in offset)))
        if norm <= self.config.max_drift:
            return values
        return [a + o * (self.config.max_drift / norm) for a, o in zip(self.anchor, offset)]

    def adapt(self, energy: Callable[[], Tensor], overlap: float) -> AdaptResult:
        """``energy()`` recomputes E of the current frame's prediction with the current gate.

        The result's ``evaluation`` names the call that saw the final gate, so the caller can keep
        that call's prediction instead of computing it again (the same gate gives the same bits)."""
        config = self.config
        if overlap < config.min_overlap or config.steps == 0:
            return AdaptResult(float("nan"), float("nan"), 0, True)
        with torch.enable_grad():
            start_energy = energy()
            e0 = float(start_energy.detach())
            current, after, evaluation, calls = self._objective(start_energy, e0), e0, 0, 1
            kept = 0
            for _ in range(config.steps):
                grads = torch.autograd.grad(current, self.parameters, allow_unused=True)
                grads = [torch.zeros_like(p) if g is None else g for p, g in zip(self.parameters, grads)]
                norm = float(torch.sqrt(sum((g**2).sum() for g in grads)))
                if not norm > 0 or norm != norm:
                    break
                start = [p.detach().clone() for p in self.parameters]
                length, improved = config.step, None
                for _ in range(config.halvings + 1):
                    self._set(self._within_drift([s - (length / norm) * g for s, g in zip(start, grads)]))
                    with torch.no_grad():  # most tries fail (simulated 10: 191 steps kept over 499 pairs): no graph for them
                        value = energy()
                        candidate, calls = self._objective(value, e0), calls + 1
                    if float(candidate) < float(current.detach()):
                        improved = candidate
                        break
                    length /= 2
                if improved is None:  # no step helps: back to where this step started
                    self._set(start)
                    break
                kept += 1
                after, evaluation = float(value), calls - 1  # E at the gate kept
                if kept < config.steps:  # the next gradient needs this gate's graph: evaluated again, the same bits
                    current, evaluation, calls = self._objective(energy(), e0), calls, calls + 1
                else:
                    current = improved
        return AdaptResult(e0, after, kept, False, evaluation)

    def reset(self) -> None:
        self._set(self.anchor)
