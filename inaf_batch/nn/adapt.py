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

import functools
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

    def adapt(self, energy: Callable[[], Tensor], overlap: float,
              energies: Callable[[list[list[Tensor]]], Sequence[Tensor]] | None = None) -> AdaptResult:
        """``energy()`` recomputes E of the current frame's prediction with the current gate.

        ``energies(candidates)``, where given, evaluates E at several candidate gates (parameter
        values in ``parameters``' order) in one call, without a graph: a step whose full length
        fails then tries all its halvings in that one call instead of one call each. Either way the first
        candidate that lowers the objective is kept, and the energy reported for the gate kept is
        a call's. (A batch's products may differ from one call's in the last bits, so a near tie
        can go the other way: on simulated KITTI 10, the regression's eleven drives and six of the
        seven held-out drives every prediction came out the same bits as trying one at a time; in
        the tunnel with turns one pair of 399 did, moving the path by 6 micrometres.)

        The result's ``evaluation`` names the call of ``energy()`` that saw the final gate, so the
        caller can keep that call's prediction instead of computing it again (the same gate gives
        the same bits)."""
        config = self.config
        if overlap < config.min_overlap or config.steps == 0:
            return AdaptResult(float("nan"), float("nan"), 0, True)
        calls = 0

        def call() -> Tensor:
            nonlocal calls
            calls += 1
            return energy()

        with torch.enable_grad():
            start_energy = call()
            e0 = float(start_energy.detach())
            current, after, evaluation = self._objective(start_energy, e0), e0, 0
            kept = 0
            for _ in range(config.steps):
                grads = torch.autograd.grad(current, self.parameters, allow_unused=True)
                grads = [torch.zeros_like(p) if g is None else g for p, g in zip(self.parameters, grads)]
                norm = float(torch.sqrt(sum((g**2).sum() for g in grads)))
                if not norm > 0 or norm != norm:
                    break
                start = [p.detach().clone() for p in self.parameters]
                with torch.no_grad():
                    halved = functools.partial(self._halved_step, start, grads, norm)
                    found = self._first_better(halved, config.halvings + 1, float(current.detach()), e0, call, energies)
                if found is None:  # no step helps: back to where this step started
                    self._set(start)
                    break
                value, seen_by_call = found
                kept += 1
                if kept < config.steps:  # the next gradient needs this gate's graph: evaluated again, the same bits
                    value = call()
                    current = self._objective(value, e0)
                elif not seen_by_call:  # the frame's prediction comes from a call at the gate it ends with
                    with torch.no_grad():
                        value = call()
                after, evaluation = float(value.detach()), calls - 1
        return AdaptResult(e0, after, kept, False, evaluation)

    def _halved_step(self, start: list[Tensor], grads: list[Tensor], norm: float, halvings: int) -> list[Tensor]:
        """The gate one step of ``config.step`` halved ``halvings`` times down the normalised gradient from ``start``."""
        return self._within_drift([s - (self.config.step / 2**halvings / norm) * g for s, g in zip(start, grads)])

    def _first_better(self, halved: Callable[[int], list[Tensor]], count: int, current: float, scale: float,
                      call: Callable[[], Tensor],
                      energies: Callable[[list[list[Tensor]]], Sequence[Tensor]] | None) -> tuple[Tensor, bool] | None:
        """The first of the ``count`` tries ``halved(0), halved(1), ...`` whose objective is under
        ``current``, set as the gate: (its E, whether the last ``call()`` saw it); None when none
        is. A try is made only when it is needed, and runs without a graph. The
        full step is tried alone: where the feedback is clear it is kept at once (a straight
        tunnel: every step of every pair), and a batch would evaluate the halvings for nothing.
        Where it fails, as it mostly does (simulated 10: 191 steps kept over 499 pairs), the
        halvings are tried as one batch where ``energies`` allows."""
        alone = count if energies is None else 1
        for i in range(alone):
            self._set(halved(i))
            value = call()
            if float(self._objective(value, scale)) < current:
                return value, True
        if energies is None or count == 1:
            return None
        tries = [halved(i) for i in range(1, count)]
        for values, value in zip(tries, energies(tries), strict=True):
            self._set(values)
            if float(self._objective(value, scale)) < current:
                return value, False
        return None

    def reset(self) -> None:
        self._set(self.anchor)
