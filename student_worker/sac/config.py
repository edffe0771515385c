"""Hyper-parameters of the SAC student (AGAIN paper, Appendix "Soft Actor-Critic").

The defaults are the paper's settings: (400, 300) ReLU networks for the policy and the Q
functions, Adam with learning rate 1e-3, batches of 1000, a fixed entropy coefficient of
0.005, one gradient step every 10 environment steps. The paper used OpenAI Spinning Up's
2018 SAC, whose remaining defaults (gamma 0.99, polyak 0.995, a replay buffer of 2M
transitions (the paper's 20M-step runs keep the last 2M), 10k initial uniform-random
actions) are kept here too. The 2018 version also learned a V network; twin Q functions
with target Q functions (Haarnoja et al. 2018b, "SAC: algorithms and applications") are
its modern equivalent and are used instead.

The matrix products run in bf16 where the hardware multiplies bf16 natively and in fp32
elsewhere (``precision="auto"``): on the learning-parity benchmark
(``benchmarks/sac_learning_parity.py``) bf16 learns as fp32 and Stable-Baselines3 do, at
2-2.5x the speed where it is native.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["Precision", "SACConfig", "UpdateSchedule", "resolve_precision"]

Precision = Literal["auto", "fp32", "bf16"]
UpdateSchedule = Literal["episode_end", "interleaved"]


@dataclass(frozen=True)
class SACConfig:
    """Frozen, typed SAC settings; every field is written into each checkpoint."""

    hidden_sizes: tuple[int, ...] = (400, 300)
    """Hidden layer widths of the policy and of each Q network (ReLU between layers)."""

    lr: float = 1e-3
    """Adam learning rate of the policy, the Q networks and (if tuned) log(alpha)."""

    batch_size: int = 1000
    """Transitions per gradient step, sampled uniformly with replacement from the buffer."""

    gamma: float = 0.99
    """Discount factor of the soft Bellman target."""

    polyak: float = 0.995
    """Target networks follow ``theta_targ <- polyak * theta_targ + (1 - polyak) * theta``
    after every gradient step."""

    ent_coef: float = 0.005
    """Entropy coefficient alpha (the paper's 0.005). The initial value when
    ``auto_entropy`` is on."""

    auto_entropy: bool = False
    """Tune alpha by gradient descent on ``-log(alpha) * (log pi + target_entropy)``
    (Haarnoja et al. 2018b, Eq. 18) instead of keeping it fixed. Off in the paper."""

    target_entropy: float | None = None
    """Target entropy for ``auto_entropy``; ``None`` means ``-dim(A)``."""

    buffer_size: int = 2_000_000
    """Replay buffer capacity in transitions (FIFO once full)."""

    random_steps: int = 10_000
    """The first ``random_steps`` exploration actions are uniform over the action box, not
    drawn from the policy (Spinning Up's ``start_steps``)."""

    update_after: int = 1000
    """No gradient step before this many transitions are stored. The 2018 reference had no
    such delay and sampled a batch of 1000 with replacement from whatever few transitions
    its buffer held; waiting for one batch worth of data removes that artefact and changes
    at most ``update_after / train_freq`` of the run's millions of gradient steps."""

    train_freq: int = 10
    """Environment steps per gradient step (``"episode_end"``), or per burst of
    ``gradient_steps`` gradient steps (``"interleaved"``)."""

    gradient_steps: int = 1
    """Gradient steps of one burst in the ``"interleaved"`` schedule: after every
    ``train_freq``-th environment step, ``gradient_steps`` steps in a row (Stable-Baselines3's
    ``train_freq`` / ``gradient_steps`` pair; RL Zoo's BipedalWalker-v3 setting is 64 / 64).
    Must be 1 with ``"episode_end"``, whose ratio is ``1 / train_freq`` by construction."""

    update_schedule: UpdateSchedule = "episode_end"
    """When the gradient steps run.

    ``"episode_end"`` (default, the reference's behaviour): after each episode of length L,
    ``ceil(L / train_freq)`` steps in a row, so the policy is constant within an episode, as
    in the paper. ``"interleaved"``: ``gradient_steps`` steps after every ``train_freq``-th
    environment step (Stable-Baselines3's ``train_freq`` / ``gradient_steps``), which spreads
    the compute evenly instead of pausing for up to 200 steps at the end of a 2000-step
    episode. With ``gradient_steps = 1`` both give the same number of gradient steps up to
    the per-episode rounding of the ceiling.
    """

    log_std_bounds: tuple[float, float] = (-20.0, 2.0)
    """Clamp of the policy's log standard deviation before exponentiation (numerical
    safety, as in Spinning Up)."""

    precision: Precision = "auto"
    """Precision of the matrix products in the gradient steps (default ``"auto"``).

    ``"bf16"`` runs them in bfloat16 (AMX units on recent Intel CPUs, tensor cores on
    GPUs) while the master weights, the optimiser state, the Q output layer's sum and
    bias, the losses, the targets and the log-probabilities stay fp32 (see
    :mod:`student_worker.sac.networks`). Acting always runs in fp32. ``benchmarks/sac_speed.py``
    measures the speed, ``benchmarks/sac_learning_parity.py`` compares the learning curves.

    ``"auto"`` picks bf16 where ``device`` multiplies bf16 matrices natively (AMX or
    AVX512-BF16 CPUs, bf16-capable GPUs: :func:`student_worker.hardware.bf16_is_native`)
    and fp32 elsewhere, where bf16 is emulated and 2-3x slower. An agent resolves it
    when it is built (:func:`resolve_precision`), so its checkpoints record the precision
    it really used and a resumed run keeps it, whatever machine it resumes on.
    """

    device: str = "cpu"
    """Torch device of the networks and the gradient steps (``"cpu"``, ``"cuda"``,
    ``"cuda:1"``...). The replay buffer always lives in host memory."""

    num_threads: int | None = 1
    """``torch.set_num_threads`` applied when an agent is built: one intra-op thread per
    learner, so that several learners share a machine without oversubscribing it.
    ``None`` leaves the process setting as it is."""

    def __post_init__(self) -> None:
        if not self.hidden_sizes or any(h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive widths, got {self.hidden_sizes}")
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 <= self.polyak <= 1.0:
            raise ValueError(f"polyak must be in [0, 1], got {self.polyak}")
        if self.ent_coef <= 0:
            raise ValueError(f"ent_coef must be > 0, got {self.ent_coef}")
        if self.buffer_size < 1:
            raise ValueError(f"buffer_size must be >= 1, got {self.buffer_size}")
        if self.random_steps < 0 or self.update_after < 0:
            raise ValueError("random_steps and update_after must be >= 0")
        if self.train_freq < 1:
            raise ValueError(f"train_freq must be >= 1, got {self.train_freq}")
        if self.update_schedule not in ("episode_end", "interleaved"):
            raise ValueError(f"unknown update_schedule {self.update_schedule!r}")
        if self.gradient_steps < 1:
            raise ValueError(f"gradient_steps must be >= 1, got {self.gradient_steps}")
        if self.gradient_steps != 1 and self.update_schedule != "interleaved":
            raise ValueError(
                "gradient_steps > 1 needs update_schedule='interleaved' "
                f"(got {self.update_schedule!r}, whose ratio is 1 / train_freq)"
            )
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {self.precision!r}")
        lo, hi = self.log_std_bounds
        if not lo < hi:
            raise ValueError(f"log_std_bounds must be increasing, got {self.log_std_bounds}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1 or None, got {self.num_threads}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (for checkpoints and result folders)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SACConfig:
        """Inverse of :meth:`to_dict`; rejects unknown keys."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise TypeError(f"unknown SACConfig fields: {sorted(unknown)}")
        kwargs = dict(data)
        for name in ("hidden_sizes", "log_std_bounds"):
            if name in kwargs:
                kwargs[name] = tuple(kwargs[name])
        return cls(**kwargs)


def resolve_precision(config: SACConfig) -> SACConfig:
    """``config`` with ``precision="auto"`` replaced by what its device runs natively:
    ``"bf16"`` where :func:`~student_worker.hardware.bf16_is_native`, else ``"fp32"``.
    A config that names a precision is returned as it is."""
    if config.precision != "auto":
        return config
    from student_worker.hardware import bf16_is_native

    native = bf16_is_native(config.device)
    return dataclasses.replace(config, precision="bf16" if native else "fp32")
