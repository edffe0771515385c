"""GoalGAN's networks and one training round as a picklable job (:class:`GANTrainJob`).

A PyTorch port of TeachMyAgent's ``teachers/utils/gan/gan.py`` (``FCGAN``, itself from
rllab-curriculum) as GoalGAN configures it (``goal_gan.py`` and ``generator.py``):

- generator: noise (one number per task dimension, N(0, 1)) -> two ReLU layers of
  ``generator_hidden`` (256) -> tanh, one output per task dimension;
- discriminator: goal -> two leaky-ReLU layers (slope 0.1) of ``discriminator_hidden``
  (128) -> one linear output;
- Xavier-uniform weights, zero biases (``tf.contrib.layers.xavier_initializer``,
  ``tf.layers.dense``); float32;
- LSGAN losses: the discriminator regresses ``2 y - 1`` (labelled goals: +1 for goals of
  intermediate difficulty, -1 for the others; generated goals -1), the generator pushes
  its goals' score to +1 (:func:`discriminator_loss`, :func:`generator_loss`);
- one round = ``iterations`` times: the next batch of 64 labelled goals (cycling through
  them in order, the whole set when it is smaller), 64 generated goals, one RMSProp step
  of the discriminator on the 128, then one RMSProp step of the generator on the same
  noise (``default_generator_iters = default_discriminator_iters = 1``); RMSProp at
  lr 0.001 with TensorFlow 1's rule (:func:`torch_support.rmsprop_step`).

Goals are given to the networks normalised as the reference's ``StateGAN`` does:
``(goal - centre) / (2 * half_width)``, so the box maps onto [-0.5, 0.5] and the tanh's
range onto twice the box (:func:`normalise`, :func:`denormalise`).

The job holds everything it needs as numpy arrays (weights, RMSProp accumulators, the
labelled goals, a seed) and returns new ones: the teacher runs it through its runner
(in-process, or in the service's refit workers), and the result is the same anywhere.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.teachers.torch_support import (
    Params,
    frozen,
    glorot_uniform,
    one_torch_thread,
    rmsprop_step,
    to_arrays,
    to_tensors,
)

__all__ = [
    "BATCH_SIZE",
    "LEARNING_RATE",
    "GANTrainJob",
    "GANTrainResult",
    "GeneratorSampler",
    "denormalise",
    "discriminator_forward",
    "discriminator_loss",
    "discriminator_shapes",
    "feed_indices",
    "frame",
    "generator_forward",
    "generator_loss",
    "generator_shapes",
    "initial_params",
    "initial_rms",
    "normalise",
]

BATCH_SIZE = 64
"""``DEFAULT_GAN_CONFIGS['batch_size']``."""
LEARNING_RATE = 1e-3
"""``RMSPropOptimizer(0.001)`` for both networks."""
LEAKY_SLOPE = 0.1
"""The discriminator's ``tf.maximum(0.1 * out, out)``."""
HALF_WIDTH_PAD = 1e-6
"""GoalGAN's ``state_range = 0.5 * (maxs - mins) + 1e-6``."""
LAYERS = 2
"""Hidden layers of each network (``generator_layers=[256, 256]``, ``[128, 128]``)."""


def _shapes(sizes: list[int]) -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {}
    for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
        shapes[f"{i}.w"] = (fan_in, fan_out)
        shapes[f"{i}.b"] = (fan_out,)
    return shapes


def generator_shapes(dim: int, hidden: int) -> dict[str, tuple[int, ...]]:
    """The generator's parameter shapes: noise of ``dim`` numbers -> ``dim`` outputs."""
    return _shapes([dim] + [hidden] * LAYERS + [dim])


def discriminator_shapes(dim: int, hidden: int) -> dict[str, tuple[int, ...]]:
    return _shapes([dim] + [hidden] * LAYERS + [1])


def initial_params(rng: np.random.Generator, shapes: dict[str, tuple[int, ...]]) -> Params:
    """Xavier-uniform weights, zero biases, float32."""
    params: Params = {}
    for name, shape in shapes.items():
        if name.endswith(".w"):
            value = glorot_uniform(rng, shape[0], shape[1])
        else:
            value = np.zeros(shape)
        params[name] = frozen(value.astype(np.float32))
    return params


def initial_rms(shapes: dict[str, tuple[int, ...]]) -> Params:
    """RMSProp's mean squares before the first step: ones, as TensorFlow 1."""
    return {name: frozen(np.ones(shape, dtype=np.float32)) for name, shape in shapes.items()}


def normalise(goals: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Goals (task coordinates) as the networks see them: the box onto [-0.5, 0.5]."""
    centre, half = frame(low, high)
    return (goals - centre) / (2.0 * half)


def denormalise(outputs: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The generator's outputs in task coordinates (before noise and clipping)."""
    centre, half = frame(low, high)
    return centre + outputs * (2.0 * half)


def frame(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference's ``state_center`` and ``state_range`` (half width + 1e-6)."""
    width = high - low
    return low + 0.5 * width, 0.5 * width + HALF_WIDTH_PAD


# -- the networks and the losses (torch tensors) -----------------------------------------


def generator_forward(torch: Any, params: dict[str, Any], noise: Any) -> Any:
    out = noise
    for i in range(LAYERS):
        out = torch.relu(out @ params[f"{i}.w"] + params[f"{i}.b"])
    return torch.tanh(out @ params[f"{LAYERS}.w"] + params[f"{LAYERS}.b"])


def discriminator_forward(torch: Any, params: dict[str, Any], goals: Any) -> Any:
    out = goals
    for i in range(LAYERS):
        out = out @ params[f"{i}.w"] + params[f"{i}.b"]
        out = torch.maximum(LEAKY_SLOPE * out, out)
    return out @ params[f"{LAYERS}.w"] + params[f"{LAYERS}.b"]


def discriminator_loss(torch: Any, scores: Any, labels: Any) -> Any:
    """LSGAN: mean of ``(2 y - 1 - D(x))^2`` (label 1 -> target +1, label 0 -> -1)."""
    return torch.mean(torch.square(2.0 * labels - 1.0 - scores))


def generator_loss(torch: Any, scores: Any) -> Any:
    """LSGAN: mean of ``(D(G(z)) - 1)^2``: generated goals should score as labelled-1."""
    return torch.mean(torch.square(scores - 1.0))


def feed_indices(n: int, batch_size: int, batches: int) -> Iterator[np.ndarray]:
    """Row indices of the successive batches of ``batch_feed_array``: the whole set each
    time when it holds at most ``batch_size`` rows, else consecutive windows of
    ``batch_size`` rows that wrap around the end."""
    if n <= batch_size:
        whole = np.arange(n)
        for _ in range(batches):
            yield whole
        return
    start = 0
    for _ in range(batches):
        yield (start + np.arange(batch_size)) % n
        start = (start + batch_size) % n


@dataclass(frozen=True)
class GANTrainResult:
    generator: Params
    discriminator: Params
    generator_rms: Params
    discriminator_rms: Params
    discriminator_loss: float
    """The last discriminator step's loss (the reference's ``dis_log_loss``)."""
    generator_loss: float


@dataclass(frozen=True)
class GANTrainJob:
    """One GAN training round (``FCGAN.train(X, Y, outer_iters)``), as plain values."""

    generator: Params
    discriminator: Params
    generator_rms: Params
    discriminator_rms: Params
    goals: np.ndarray
    """(n, dim) float32, normalised (:func:`normalise`)."""
    labels: np.ndarray
    """(n,) float32, 1 for a goal of intermediate difficulty, else 0."""
    iterations: int
    """``outer_iters``: 250 per round in GoalGAN, 500 for the pretraining."""
    seed: int
    """Seeds the ``torch.Generator`` of the generator's noise."""

    def run(self) -> GANTrainResult:
        with one_torch_thread() as torch:
            return self._train(torch)

    def _train(self, torch: Any) -> GANTrainResult:
        gen = to_tensors(torch, self.generator, requires_grad=True)
        dis = to_tensors(torch, self.discriminator, requires_grad=True)
        gen_ms = to_tensors(torch, self.generator_rms)
        dis_ms = to_tensors(torch, self.discriminator_rms)
        goals = torch.tensor(np.asarray(self.goals, dtype=np.float32))
        labels = torch.tensor(np.asarray(self.labels, dtype=np.float32).reshape(-1, 1))
        noise_size = self.generator["0.w"].shape[0]
        fake_labels = torch.zeros((BATCH_SIZE, 1), dtype=torch.float32)
        rng = torch.Generator().manual_seed(self.seed)
        d_loss = g_loss = float("nan")
        for rows in feed_indices(goals.shape[0], BATCH_SIZE, self.iterations):
            index = torch.from_numpy(rows)
            noise = torch.randn((BATCH_SIZE, noise_size), generator=rng, dtype=torch.float32)
            with torch.no_grad():
                fake = generator_forward(torch, gen, noise)
            batch = torch.cat([goals[index], fake])
            targets = torch.cat([labels[index], fake_labels])
            loss = discriminator_loss(torch, discriminator_forward(torch, dis, batch), targets)
            grads = dict(zip(dis, torch.autograd.grad(loss, list(dis.values())), strict=True))
            rmsprop_step(torch, dis, dis_ms, grads, LEARNING_RATE)
            d_loss = float(loss.detach())
            # The generator's step, on the noise of this iteration's generated goals.
            scores = discriminator_forward(torch, dis, generator_forward(torch, gen, noise))
            loss = generator_loss(torch, scores)
            grads = dict(zip(gen, torch.autograd.grad(loss, list(gen.values())), strict=True))
            rmsprop_step(torch, gen, gen_ms, grads, LEARNING_RATE)
            g_loss = float(loss.detach())
        return GANTrainResult(
            to_arrays(gen), to_arrays(dis), to_arrays(gen_ms), to_arrays(dis_ms), d_loss, g_loss
        )


class GeneratorSampler:
    """The generator's forward pass in numpy (float32), for sampling one goal at a time.

    Sampling runs on the service's event loop at every GAN goal: numpy costs a fraction
    of torch's per-operation overhead on one row, and the service process then needs
    torch only for training. The arithmetic is :func:`generator_forward`'s (a test
    checks them equal up to float32 rounding).
    """

    def __init__(self, generator: Params) -> None:
        self._params = generator

    def __call__(self, noise: np.ndarray) -> np.ndarray:
        """Outputs (float32 values, as float64) for the rows of ``noise``."""
        out = np.asarray(noise, dtype=np.float32)
        params = self._params
        for i in range(LAYERS):
            out = np.maximum(out @ params[f"{i}.w"] + params[f"{i}.b"], np.float32(0.0))
        out = np.tanh(out @ params[f"{LAYERS}.w"] + params[f"{LAYERS}.b"])
        return out.astype(np.float64)
