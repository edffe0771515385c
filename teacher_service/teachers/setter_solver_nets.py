"""Setter-Solver's networks, its three setter losses, and one update as a picklable job.

A PyTorch port of TeachMyAgent's ``teachers/utils/setter_solver_utils.py`` (after
Racanière & Lampinen et al., "Automated curricula through setter-solver interactions",
ICLR 2020, and their published Sonnet building blocks), as ``setter_solver.py`` configures
it. Everything is float64, as the reference (its placeholders, hence its variables, are
``tf.float64``).

**Setter**: a conditional R-NVP (``FlatRnvp``) from a latent z ~ N(0, I) of the goal's
dimension to a goal in (0, 1)^d, conditioned on a feasibility f in (0, 1). Three blocks of
three affine couplings each: left-to-right (the second half of z scaled and shifted given
the first), right-to-left (the reverse), interlaced (even positions given odd ones). Each
coupling has a scale and a translation network, each a ``Highway`` net: a linear layer to
``hidden`` units, tanh, three highway blocks ``y + (tanh(a) - y) * sigmoid(g)`` with ``(a,
g)`` one linear layer of ``2 * hidden``, then a linear output; its input is the
conditioning part of z with f appended. ``scale = 0.01 + softplus_atan(s)`` (the
reference's slowly decaying softplus), ``z2' = z2 * scale + t``. A final sigmoid maps onto
(0, 1). ``log_p`` tracks the goal's log density (up to the Gaussian's constant) through
every step, both ways: :func:`setter_sample` (z -> goal) and :func:`setter_infer` (goal ->
z). Weights: Sonnet's default, truncated normal of std 1/sqrt(fan_in), zero biases.

**Judge**: an MLP from a goal in (0, 1)^d to the logit of its probability of success:
two ReLU layers of 64, one linear output (the reference passes ``hidden_sizes=[64, 64,
64]`` but builds ``MLP(layer_sizes[1:])`` from ``[64, 64, 64, 1]``: two hidden layers).

**One update** (:class:`SetterSolverTrainJob`, every ``ss_update_frequency`` episodes, on
the goals proposed since the last one, each with the feasibility it was drawn with and
its binary success):

1. the judge: one Adam step (lr 3e-4) on the sigmoid cross-entropy of its logits
   against the successes;
2. the setter: one Adam step (lr 3e-4) on the sum of three losses
   (:func:`feasibility_loss`, :func:`validity_loss`, :func:`coverage_loss`):

   - feasibility: mean of ``(judge(g) - logit(f))^2`` over the goals ``g`` the setter
     generates for feasibility ``f``: the setter should propose goals the (just updated)
     judge rates as feasible as asked;
   - validity: mean of ``-log p(g | f)`` over the goals that succeeded (plus uniform
     noise in [0, ``setter_loss_noise_ub``), clipped to [1e-4, 1 - 1e-4]), with their f:
     the setter should be able to propose goals that were achieved;
   - coverage: mean of ``log p(g | f)`` over generated goals: the setter's entropy up.

   As in the reference code, the "generated goals" of feasibility and coverage are not
   fresh draws: they are the buffer's goals regenerated from their own latents (inferred
   with the setter's current weights, as constants) and their own feasibilities.

Judge and setter each have their own TensorFlow-1 Adam (:func:`torch_support.adam_step`),
whose moments and step count are part of the state.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import expit as _expit

from teacher_service.teachers.torch_support import (
    AdamState,
    Params,
    adam_step,
    frozen,
    one_torch_thread,
    to_arrays,
    to_tensors,
    truncated_normal,
)

__all__ = [
    "BLOCKS",
    "COUPLINGS",
    "JUDGE_HIDDEN",
    "LEARNING_RATE",
    "SetterSampler",
    "SetterSolverTrainJob",
    "SetterSolverTrainResult",
    "coverage_loss",
    "feasibility_loss",
    "initial_params",
    "judge_forward",
    "judge_loss",
    "judge_shapes",
    "setter_infer",
    "setter_losses",
    "setter_sample",
    "setter_shapes",
    "validity_loss",
]

BLOCKS = 3
"""``num_blocks=3``."""
HIGHWAY_BLOCKS = 3
"""``num_layers_per_block=3``: highway blocks in each scale / translation network."""
COUPLINGS = ("l2r", "r2l", "il")
"""Left-to-right, right-to-left, interlaced: the couplings of one block, in order."""
JUDGE_HIDDEN = 64
JUDGE_LAYERS = 2
LEARNING_RATE = 3e-4
"""``AdamOptimizer(learning_rate=3e-4)`` for both networks."""
MIN_SCALE = 1e-2
"""``_MIN_SCALE``: the couplings' scale never goes below it."""
VALIDITY_CLIP = 1e-4
"""Noisy succeeded goals are clipped to [1e-4, 1 - 1e-4] "to match the sigmoid"."""
_SOFTPLUS_TAIL = -30.0
_SOFT_CLIP = 1e6


# -- structure ----------------------------------------------------------------------------


def coupling_indices(dim: int, kind: str) -> tuple[list[int], list[int]]:
    """(conditioning, transformed) positions of a coupling of ``kind`` on ``dim`` numbers."""
    half = dim // 2
    if kind == "l2r":
        return list(range(half)), list(range(half, dim))
    if kind == "r2l":
        return list(range(half, dim)), list(range(half))
    if kind == "il":
        return list(range(1, dim, 2)), list(range(0, dim, 2))
    raise ValueError(f"unknown coupling {kind!r}")


def _couplings(dim: int) -> list[tuple[str, str, list[int], list[int]]]:
    """(prefix, kind, conditioning, transformed) of every coupling, in forward order.

    A coupling that transforms nothing (right-to-left on one dimension) is the identity
    and has no networks.
    """
    out = []
    for block in range(BLOCKS):
        for kind in COUPLINGS:
            cond, moved = coupling_indices(dim, kind)
            if moved:
                out.append((f"b{block}.{kind}", kind, cond, moved))
    return out


def _highway_shapes(prefix: str, fan_in: int, hidden: int, fan_out: int) -> dict:
    shapes = {f"{prefix}.in.w": (fan_in, hidden), f"{prefix}.in.b": (hidden,)}
    for k in range(HIGHWAY_BLOCKS):
        shapes[f"{prefix}.g{k}.w"] = (hidden, 2 * hidden)
        shapes[f"{prefix}.g{k}.b"] = (2 * hidden,)
    shapes[f"{prefix}.out.w"] = (hidden, fan_out)
    shapes[f"{prefix}.out.b"] = (fan_out,)
    return shapes


def setter_shapes(dim: int, hidden: int) -> dict[str, tuple[int, ...]]:
    """Every setter parameter's shape (the scale ``s`` and translation ``t`` networks of
    each coupling)."""
    shapes: dict[str, tuple[int, ...]] = {}
    for prefix, _, cond, moved in _couplings(dim):
        for net in ("s", "t"):
            shapes.update(_highway_shapes(f"{prefix}.{net}", len(cond) + 1, hidden, len(moved)))
    return shapes


def judge_shapes(dim: int) -> dict[str, tuple[int, ...]]:
    sizes = [dim] + [JUDGE_HIDDEN] * JUDGE_LAYERS + [1]
    shapes: dict[str, tuple[int, ...]] = {}
    for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
        shapes[f"{i}.w"] = (fan_in, fan_out)
        shapes[f"{i}.b"] = (fan_out,)
    return shapes


def initial_params(rng: np.random.Generator, shapes: dict[str, tuple[int, ...]]) -> Params:
    """Sonnet 1's ``snt.Linear`` defaults: truncated normal weights of std 1/sqrt(fan_in),
    zero biases; float64."""
    params: Params = {}
    for name, shape in shapes.items():
        if name.endswith(".w"):
            value = truncated_normal(rng, shape, 1.0 / math.sqrt(shape[0]))
        else:
            value = np.zeros(shape)
        params[name] = frozen(value.astype(np.float64))
    return params


# -- the networks (torch tensors) ---------------------------------------------------------


def _linear(params: dict[str, Any], name: str, x: Any) -> Any:
    return x @ params[f"{name}.w"] + params[f"{name}.b"]


def highway(torch: Any, params: dict[str, Any], prefix: str, x: Any) -> Any:
    y = torch.tanh(_linear(params, f"{prefix}.in", x))
    for k in range(HIGHWAY_BLOCKS):
        to_tanh, to_gate = torch.chunk(_linear(params, f"{prefix}.g{k}", y), 2, dim=-1)
        y = y + (torch.tanh(to_tanh) - y) * torch.sigmoid(to_gate)
    return _linear(params, f"{prefix}.out", y)


def softplus_atan(torch: Any, x: Any) -> Any:
    """The reference's ``_softplus``: ``x (atan(x) / pi + 1/2) + 1/pi`` after a soft clip
    at 1e6, ``1 / (3 pi x^2)`` below -30 (its limit, computed on a safe input so that the
    branch not taken has a finite gradient too)."""
    scale = _SOFT_CLIP / (math.pi / 2.0)
    x = scale * torch.atan(x / scale)
    y = x * (torch.atan(x) / math.pi + 0.5) + 1.0 / math.pi
    tail = x < _SOFTPLUS_TAIL
    safe = torch.where(tail, x, torch.full_like(x, _SOFTPLUS_TAIL - 1.0))
    return torch.where(tail, 1.0 / (3.0 * math.pi * torch.square(safe)), y)


def _log_sigmoid_differential(torch: Any, x: Any) -> Any:
    """``log sigmoid'(x) = log sigmoid(x) + log sigmoid(-x)`` (``ClippedSigmoid``, no clip)."""
    return torch.nn.functional.logsigmoid(x) + torch.nn.functional.logsigmoid(-x)


def _coupling(
    torch: Any,
    params: dict[str, Any],
    prefix: str,
    cond: list[int],
    moved: list[int],
    z: Any,
    log_p: Any,
    condition: Any,
    inverse: bool,
) -> tuple[Any, Any]:
    conditioning, target = z[:, cond], z[:, moved]
    inputs = torch.cat([conditioning, condition], dim=1)
    scale = MIN_SCALE + softplus_atan(torch, highway(torch, params, f"{prefix}.s", inputs))
    shift = highway(torch, params, f"{prefix}.t", inputs)
    target = (target - shift) / scale if inverse else target * scale + shift
    log_p = log_p - torch.sum(torch.log(scale), dim=-1)
    order = cond + moved
    back = [order.index(i) for i in range(len(order))]
    return torch.cat([conditioning, target], dim=1)[:, back], log_p


def setter_sample(torch: Any, params: dict[str, Any], latent: Any, condition: Any) -> tuple:
    """Goals in (0, 1)^d for ``latent`` (n, d) and ``condition`` (n, 1), with their log
    densities (n,) (``FlatRnvp._build_sample``)."""
    dim = latent.shape[1]
    log_p = -0.5 * torch.sum(torch.square(latent), dim=1)
    z = latent
    for prefix, _, cond, moved in _couplings(dim):
        z, log_p = _coupling(torch, params, prefix, cond, moved, z, log_p, condition, False)
    log_p = log_p - torch.sum(_log_sigmoid_differential(torch, z), dim=1)
    return torch.sigmoid(z), log_p


def setter_infer(torch: Any, params: dict[str, Any], goals: Any, condition: Any) -> tuple:
    """Latents (n, d) of ``goals`` in (0, 1)^d and their log densities (n,)
    (``FlatRnvp._build_infer``)."""
    dim = goals.shape[1]
    z = -torch.log(1.0 / goals - 1.0)
    log_p = -torch.sum(_log_sigmoid_differential(torch, z), dim=1)
    for prefix, _, cond, moved in reversed(_couplings(dim)):
        z, log_p = _coupling(torch, params, prefix, cond, moved, z, log_p, condition, True)
    log_p = log_p - 0.5 * torch.sum(torch.square(z), dim=1)
    return z, log_p


def judge_forward(torch: Any, params: dict[str, Any], goals: Any) -> Any:
    """Logits (n, 1) of the judged probability that each goal is achieved."""
    out = goals
    for i in range(JUDGE_LAYERS):
        out = torch.relu(out @ params[f"{i}.w"] + params[f"{i}.b"])
    return out @ params[f"{JUDGE_LAYERS}.w"] + params[f"{JUDGE_LAYERS}.b"]


# -- the losses ---------------------------------------------------------------------------


def judge_loss(torch: Any, logits: Any, successes: Any) -> Any:
    """Sigmoid cross-entropy of the judge's logits against the binary successes."""
    return torch.nn.functional.binary_cross_entropy_with_logits(logits, successes)


def feasibility_loss(torch: Any, judged_logits: Any, feasibility: Any) -> Any:
    """Mean ``(judge(g) - logit(f))^2`` over generated goals ``g`` and their asked ``f``."""
    return torch.mean(torch.square(judged_logits - (-torch.log(1.0 / feasibility - 1.0))))


def validity_loss(torch: Any, succeeded_log_p: Any) -> Any:
    """Mean ``-log p`` of the (noisy) succeeded goals; 0 when none succeeded (the
    reference's mean over nothing is NaN with zero gradients)."""
    if succeeded_log_p.numel() == 0:
        return torch.zeros((), dtype=succeeded_log_p.dtype)
    return torch.mean(-succeeded_log_p)


def coverage_loss(torch: Any, generated_log_p: Any) -> Any:
    """Mean ``log p`` of generated goals: minimising it raises the setter's entropy."""
    return torch.mean(generated_log_p)


@dataclass(frozen=True)
class SetterLosses:
    feasibility: Any
    validity: Any
    coverage: Any

    @property
    def total(self) -> Any:
        return self.feasibility + self.validity + self.coverage


def setter_losses(
    torch: Any,
    setter: dict[str, Any],
    judge: dict[str, Any],
    latents: Any,
    feasibilities: Any,
    succeeded: Any,
    succeeded_feasibilities: Any,
) -> SetterLosses:
    """The setter's three losses (``FlatRnvp._set_loss``), each its own tensor.

    ``latents`` (n, d) and ``feasibilities`` (n, 1) regenerate the goals that feasibility
    and coverage are computed on; ``succeeded`` (m, d) are the noisy succeeded goals with
    their ``succeeded_feasibilities`` (m, 1), for validity.
    """
    generated, generated_log_p = setter_sample(torch, setter, latents, feasibilities)
    _, succeeded_log_p = setter_infer(torch, setter, succeeded, succeeded_feasibilities)
    return SetterLosses(
        feasibility_loss(torch, judge_forward(torch, judge, generated), feasibilities),
        validity_loss(torch, succeeded_log_p),
        coverage_loss(torch, generated_log_p),
    )


# -- the update as a job ------------------------------------------------------------------


@dataclass(frozen=True)
class SetterSolverTrainResult:
    setter: Params
    setter_adam: AdamState
    judge: Params
    judge_adam: AdamState
    judge_loss: float
    feasibility_loss: float
    validity_loss: float
    coverage_loss: float
    setter_stepped: bool
    """False when the setter's loss or a gradient was not finite: its step was skipped
    (the reference's ``check_numerics`` would have stopped the run)."""


_OPEN = (float(np.nextafter(0.0, 1.0)), float(np.nextafter(1.0, 0.0)))
"""Goals are kept strictly inside (0, 1) before the inverse sigmoid (a sigmoid can round
to 1.0 in float64 for logits above ~37)."""


@dataclass(frozen=True)
class SetterSolverTrainJob:
    """One Setter-Solver update (``judge.train`` then ``setter.train``), as plain values."""

    setter: Params
    setter_adam: AdamState | None
    """None before the first update (Adam's zero moments)."""
    judge: Params
    judge_adam: AdamState | None
    goals: np.ndarray
    """(n, d) float64 goals in (0, 1)^d, as the setter proposed them."""
    feasibilities: np.ndarray
    """(n,) the feasibility each goal was drawn with."""
    successes: np.ndarray
    """(n,) 1.0 where the episode succeeded, else 0.0."""
    noise_ub: float
    """``setter_loss_noise_ub``: the validity goals' noise is U[0, noise_ub)."""
    seed: int
    """Seeds the ``torch.Generator`` of that noise."""

    def run(self) -> SetterSolverTrainResult:
        with one_torch_thread() as torch:
            return self._train(torch)

    def _train(self, torch: Any) -> SetterSolverTrainResult:
        f64 = torch.float64
        goals = torch.tensor(np.clip(np.asarray(self.goals, dtype=np.float64), *_OPEN))
        feas = torch.tensor(np.asarray(self.feasibilities, dtype=np.float64).reshape(-1, 1))
        succ = torch.tensor(np.asarray(self.successes, dtype=np.float64).reshape(-1, 1))
        judge_adam = self.judge_adam or AdamState.zeros(_shapes_of(self.judge), np.float64)
        setter_adam = self.setter_adam or AdamState.zeros(_shapes_of(self.setter), np.float64)

        # 1. The judge.
        judge = to_tensors(torch, self.judge, requires_grad=True)
        first, second = to_tensors(torch, judge_adam.first), to_tensors(torch, judge_adam.second)
        loss = judge_loss(torch, judge_forward(torch, judge, goals), succ)
        grads = dict(zip(judge, torch.autograd.grad(loss, list(judge.values())), strict=True))
        judge_steps = judge_adam.steps
        if _finite(torch, loss, grads):
            judge_steps += 1
            adam_step(torch, judge, first, second, grads, judge_steps, LEARNING_RATE)
        judge_result = (
            to_arrays(judge),
            AdamState(to_arrays(first), to_arrays(second), judge_steps),
        )
        j_loss = float(loss.detach())

        # 2. The setter, judged by the updated judge.
        setter = to_tensors(torch, self.setter, requires_grad=True)
        s_first, s_second = (
            to_tensors(torch, setter_adam.first),
            to_tensors(torch, setter_adam.second),
        )
        with torch.no_grad():
            latents, _ = setter_infer(torch, setter, goals, feas)
        won = succ[:, 0] == 1.0
        rng = torch.Generator().manual_seed(self.seed)
        noise = torch.rand((int(won.sum()), goals.shape[1]), generator=rng, dtype=f64)
        noisy = torch.clamp(goals[won] + noise * self.noise_ub, VALIDITY_CLIP, 1.0 - VALIDITY_CLIP)
        frozen_judge = {name: t.detach() for name, t in judge.items()}
        losses = setter_losses(torch, setter, frozen_judge, latents, feas, noisy, feas[won])
        total = losses.total
        grads = dict(zip(setter, torch.autograd.grad(total, list(setter.values())), strict=True))
        stepped = _finite(torch, total, grads)
        setter_steps = setter_adam.steps
        if stepped:
            setter_steps += 1
            adam_step(torch, setter, s_first, s_second, grads, setter_steps, LEARNING_RATE)
        return SetterSolverTrainResult(
            setter=to_arrays(setter),
            setter_adam=AdamState(to_arrays(s_first), to_arrays(s_second), setter_steps),
            judge=judge_result[0],
            judge_adam=judge_result[1],
            judge_loss=j_loss,
            feasibility_loss=float(losses.feasibility.detach()),
            validity_loss=float(losses.validity.detach()),
            coverage_loss=float(losses.coverage.detach()),
            setter_stepped=stepped,
        )


def _shapes_of(params: Params) -> dict[str, tuple[int, ...]]:
    return {name: tuple(value.shape) for name, value in params.items()}


def _finite(torch: Any, loss: Any, grads: dict[str, Any]) -> bool:
    return bool(torch.isfinite(loss)) and all(bool(torch.isfinite(g).all()) for g in grads.values())


class SetterSampler:
    """The setter's forward pass in numpy, proposing one goal at a time.

    Sampling runs on the service's event loop at every task: numpy's per-operation cost
    on these one-row arrays is a fraction of torch's (the ~200 small operations of the 18
    coupling networks), and the service process then needs torch only for updates. The
    arithmetic is :func:`setter_sample`'s (a test checks them equal to 1e-12); only the
    log density, which sampling does not need, is left out.
    """

    def __init__(self, setter: Params) -> None:
        self._params = setter
        self._couplings: list[tuple[str, list[int], list[int], list[int]]] = []
        self._dim: int | None = None

    def _plan(self, dim: int) -> list[tuple[str, list[int], list[int], list[int]]]:
        if self._dim != dim:
            plan = []
            for prefix, _, cond, moved in _couplings(dim):
                order = cond + moved
                plan.append((prefix, cond, moved, [order.index(i) for i in range(dim)]))
            self._couplings, self._dim = plan, dim
        return self._couplings

    def __call__(self, latent: np.ndarray, feasibility: float) -> np.ndarray:
        """The goal in (0, 1)^d for one latent (d,) and feasibility."""
        z = np.asarray(latent, dtype=np.float64).reshape(1, -1)
        condition = np.array([[float(feasibility)]])
        params = self._params
        for prefix, cond, moved, back in self._plan(z.shape[1]):
            inputs = np.concatenate([z[:, cond], condition], axis=1)
            scale = MIN_SCALE + _softplus_atan_np(_highway_np(params, f"{prefix}.s", inputs))
            shift = _highway_np(params, f"{prefix}.t", inputs)
            z = np.concatenate([z[:, cond], z[:, moved] * scale + shift], axis=1)[:, back]
        return _expit(z[0])


def _highway_np(params: Params, prefix: str, x: np.ndarray) -> np.ndarray:
    y = np.tanh(x @ params[f"{prefix}.in.w"] + params[f"{prefix}.in.b"])
    for k in range(HIGHWAY_BLOCKS):
        gates = y @ params[f"{prefix}.g{k}.w"] + params[f"{prefix}.g{k}.b"]
        half = gates.shape[1] // 2
        y = y + (np.tanh(gates[:, :half]) - y) * _expit(gates[:, half:])
    return y @ params[f"{prefix}.out.w"] + params[f"{prefix}.out.b"]


def _softplus_atan_np(x: np.ndarray) -> np.ndarray:
    scale = _SOFT_CLIP / (math.pi / 2.0)
    x = scale * np.arctan(x / scale)
    y = x * (np.arctan(x) / math.pi + 0.5) + 1.0 / math.pi
    tail = x < _SOFTPLUS_TAIL
    if tail.any():
        y = np.where(tail, 1.0 / (3.0 * math.pi * np.square(np.where(tail, x, -31.0))), y)
    return y
