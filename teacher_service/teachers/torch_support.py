"""What the neural teachers (GoalGAN, Setter-Solver) share: parameters as numpy arrays,
TensorFlow 1's optimizers in PyTorch, one torch thread, derived seeds.

The teachers are ports of TeachMyAgent's TensorFlow 1 code (Romac et al., 2021). Their
networks live here as **plain numpy arrays** (a ``Params`` dict, name -> array, in a fixed
order): that is what a teacher's ``state_dict`` holds (the tensors' bytes, no pickle),
what a training job carries to a refit worker and what it brings back. PyTorch only runs
the arithmetic, on tensors copied from those arrays.

- **Optimizers.** The reference trains with ``tf.train.RMSPropOptimizer`` (GoalGAN) and
  ``tf.train.AdamOptimizer`` (Setter-Solver). PyTorch's optimizers of the same names are
  other algorithms (RMSprop: zero-initialised accumulator, decay 0.99, epsilon outside
  the root; Adam: epsilon after the bias correction), so :func:`rmsprop_step` and
  :func:`adam_step` are TensorFlow 1's update rules, their state plain arrays too.
- **Threads.** Training results must not depend on the process's torch thread count
  (BLAS may split a product differently), so every torch computation runs inside
  :func:`one_torch_thread`, which sets the *calling thread's* intra-op pool to one thread
  for its duration (PyTorch keeps that setting per thread) and restores it.
- **Determinism.** No global RNG: initial weights come from a numpy ``Generator`` seeded
  from the teacher's seed (:func:`derived_seed`), training noise from a
  ``torch.Generator`` seeded by the job. On CPU the operations used (dense products,
  element-wise maps, reductions) are deterministic; ``torch.use_deterministic_algorithms``
  changes nothing for them (it concerns CUDA kernels and a few scatter ops), so it is
  not set.

torch is imported on first use, not with this module: the teacher service imports every
teacher, and only students of these two teachers need torch (about 2 s to import).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "AdamState",
    "Params",
    "adam_step",
    "check_params",
    "derived_seed",
    "frozen",
    "glorot_uniform",
    "in_process",
    "one_torch_thread",
    "params_from_state",
    "params_to_state",
    "rmsprop_step",
    "to_arrays",
    "to_tensors",
    "truncated_normal",
]

Params = dict[str, np.ndarray]
"""A network's parameters (or an optimizer's per-parameter state), name -> array."""

# tf.train.RMSPropOptimizer's defaults (TensorFlow 1.x).
RMSPROP_DECAY = 0.9
RMSPROP_EPSILON = 1e-10
RMSPROP_INITIAL_MS = 1.0
"""TensorFlow 1 initialises the mean-square accumulator to ones (``_create_slots``)."""
# tf.train.AdamOptimizer's defaults.
ADAM_BETA1 = 0.9
ADAM_BETA2 = 0.999
ADAM_EPSILON = 1e-8


def in_process(job: Any) -> Any:
    """The default job runner: run a training job here and now (``job.run()``)."""
    return job.run()


def derived_seed(seed: int, *keys: int) -> int:
    """A 63-bit seed for purpose ``keys`` of the teacher seeded ``seed``.

    Independent streams per purpose (initial weights, a training round), none drawn from
    the stream that samples tasks, so that when a training round runs changes no task.
    """
    state = np.random.SeedSequence([int(seed), *(int(k) for k in keys)]).generate_state(
        2, np.uint32
    )
    return (int(state[0]) << 31) ^ int(state[1])


@contextmanager
def one_torch_thread() -> Iterator[Any]:
    """``torch``, with the calling thread's intra-op pool at one thread meanwhile.

    PyTorch's ``set_num_threads`` sets OpenMP's and MKL's thread counts of the calling
    thread (each thread copies the global count once, when it first runs an operation),
    so other threads of the process keep theirs and concurrent jobs do not interfere.
    """
    import torch

    previous = torch.get_num_threads()
    if previous != 1:
        torch.set_num_threads(1)
    try:
        yield torch
    finally:
        if previous != 1:
            torch.set_num_threads(previous)


# -- parameters as arrays ----------------------------------------------------------------


def frozen(array: np.ndarray) -> np.ndarray:
    """``array`` made read-only (parameters are replaced, never changed in place)."""
    array.setflags(write=False)
    return array


def glorot_uniform(rng: np.random.Generator, fan_in: int, fan_out: int) -> np.ndarray:
    """TensorFlow's Xavier/Glorot uniform initialiser: U(-a, a), a = sqrt(6 / (in + out))."""
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    return rng.uniform(-limit, limit, size=(fan_in, fan_out))


def truncated_normal(rng: np.random.Generator, shape: tuple[int, ...], stddev: float) -> np.ndarray:
    """TensorFlow's truncated normal initialiser: N(0, stddev), values beyond two
    standard deviations redrawn (Sonnet 1's default for ``snt.Linear``, stddev
    1 / sqrt(fan_in))."""
    values = rng.standard_normal(shape)
    while True:
        outside = np.abs(values) > 2.0
        count = int(outside.sum())
        if count == 0:
            return values * stddev
        values[outside] = rng.standard_normal(count)


def check_params(
    params: Mapping[str, Any], shapes: Mapping[str, tuple[int, ...]], dtype: Any, what: str
) -> Params:
    """``params`` as read-only arrays of ``dtype`` with exactly the names and shapes of
    ``shapes`` (in its order); ValueError naming what differs."""
    if not isinstance(params, Mapping):
        raise ValueError(f"{what} must be a dict of arrays, got {type(params).__name__}")
    if set(params) != set(shapes):
        missing = sorted(set(shapes) - set(params))
        extra = sorted(set(params) - set(shapes))
        raise ValueError(f"{what}: missing {missing}, unexpected {extra}")
    checked: Params = {}
    for name, shape in shapes.items():
        value = params[name]
        if not isinstance(value, np.ndarray) or value.dtype != np.dtype(dtype):
            raise ValueError(f"{what}[{name!r}] must be a {np.dtype(dtype)} array")
        if value.shape != tuple(shape):
            raise ValueError(f"{what}[{name!r}] has shape {value.shape}, expected {shape}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{what}[{name!r}] is not finite")
        checked[name] = frozen(value.copy())
    return checked


def params_to_state(params: Params | None) -> dict[str, np.ndarray] | None:
    """Parameters for a ``state_dict`` (the arrays themselves: they are read-only)."""
    return None if params is None else dict(params)


def params_from_state(
    state: Any, shapes: Mapping[str, tuple[int, ...]], dtype: Any, what: str
) -> Params | None:
    """The inverse of :func:`params_to_state`, checked against ``shapes``."""
    return None if state is None else check_params(state, shapes, dtype, what)


def to_tensors(torch: Any, params: Params, requires_grad: bool = False) -> dict[str, Any]:
    """Tensors holding copies of ``params`` (torch's own, aligned, memory)."""
    return {
        name: torch.tensor(value, requires_grad=requires_grad) for name, value in params.items()
    }


def to_arrays(tensors: Mapping[str, Any]) -> Params:
    """Read-only numpy copies of ``tensors`` (their bytes)."""
    return {name: frozen(t.detach().numpy().copy()) for name, t in tensors.items()}


@dataclass(frozen=True)
class AdamState:
    """``tf.train.AdamOptimizer``'s slots: first and second moments, steps taken."""

    first: Params
    second: Params
    steps: int

    @classmethod
    def zeros(cls, shapes: Mapping[str, tuple[int, ...]], dtype: Any) -> AdamState:
        return cls(
            {name: frozen(np.zeros(shape, dtype=dtype)) for name, shape in shapes.items()},
            {name: frozen(np.zeros(shape, dtype=dtype)) for name, shape in shapes.items()},
            0,
        )

    def to_state(self) -> dict[str, Any]:
        return {"first": dict(self.first), "second": dict(self.second), "steps": self.steps}

    @classmethod
    def from_state(
        cls, state: Any, shapes: Mapping[str, tuple[int, ...]], dtype: Any, what: str
    ) -> AdamState:
        if not isinstance(state, Mapping):
            raise ValueError(f"{what} must be a dict")
        steps = state["steps"]
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
            raise ValueError(f"{what}: steps must be a positive integer, got {steps!r}")
        return cls(
            check_params(state["first"], shapes, dtype, f"{what}.first"),
            check_params(state["second"], shapes, dtype, f"{what}.second"),
            int(steps),
        )


# -- TensorFlow 1's optimizers ------------------------------------------------------------


def rmsprop_step(
    torch: Any,
    params: Mapping[str, Any],
    mean_squares: Mapping[str, Any],
    grads: Mapping[str, Any],
    learning_rate: float,
    decay: float = RMSPROP_DECAY,
    epsilon: float = RMSPROP_EPSILON,
) -> None:
    """One ``tf.train.RMSPropOptimizer`` step (momentum 0, not centred), in place.

    TensorFlow's kernel (``ApplyRMSProp``): ``ms += (g^2 - ms) * (1 - decay)``, then
    ``var -= lr * g / sqrt(ms + epsilon)``.
    """
    with torch.no_grad():
        for name, param in params.items():
            grad = grads[name]
            ms = mean_squares[name]
            ms.add_((grad * grad - ms) * (1.0 - decay))
            param.sub_((grad * learning_rate) / (ms + epsilon).sqrt())


def adam_step(
    torch: Any,
    params: Mapping[str, Any],
    first: Mapping[str, Any],
    second: Mapping[str, Any],
    grads: Mapping[str, Any],
    step: int,
    learning_rate: float,
    beta1: float = ADAM_BETA1,
    beta2: float = ADAM_BETA2,
    epsilon: float = ADAM_EPSILON,
) -> None:
    """Step number ``step`` (1 for the first) of ``tf.train.AdamOptimizer``, in place.

    TensorFlow's kernel (``ApplyAdam``): ``lr_t = lr sqrt(1 - beta2^t) / (1 - beta1^t)``,
    ``m = beta1 m + (1 - beta1) g``, ``v = beta2 v + (1 - beta2) g^2``,
    ``var -= lr_t m / (sqrt(v) + epsilon)`` (epsilon outside the bias correction, unlike
    ``torch.optim.Adam``).
    """
    lr_t = learning_rate * math.sqrt(1.0 - beta2**step) / (1.0 - beta1**step)
    with torch.no_grad():
        for name, param in params.items():
            grad = grads[name]
            m, v = first[name], second[name]
            m.add_((grad - m) * (1.0 - beta1))
            v.add_((grad * grad - v) * (1.0 - beta2))
            param.sub_(m * lr_t / (v.sqrt() + epsilon))
