"""Soft Actor-Critic learner (Haarnoja et al. 2018; AGAIN paper, Appendix "Soft Actor-Critic").

One gradient step (Spinning Up's formulation of SAC with twin Q functions):

* soft Bellman target, with ``a' ~ pi(.|s')`` and the *target* Q functions::

      y = r + gamma * (1 - terminated) * (min_k Q_targ_k(s', a') - alpha * log pi(a'|s'))

* critic loss ``sum_k mean((Q_k(s, a) - y)^2)``, one Adam step on both critics;
* actor loss ``mean(alpha * log pi(a~|s) - min_k Q_k(s, a~))`` with the reparameterised
  ``a~ = tanh(mean(s) + std(s) * eps)`` and the freshly updated critics, one Adam step;
* optionally, alpha tuning on ``-log(alpha) * (log pi(a~|s) + target_entropy)``;
* Polyak averaging of the target critics.

Termination (a terminal state: no bootstrap) is distinguished from truncation (a time
limit: bootstrap as usual). Only ``terminated`` enters the target.

The agent also owns the exploration schedule, so that it is part of a checkpoint: the
first ``random_steps`` exploration actions are uniform, and :meth:`SACAgent.observe` runs
the gradient steps that are due (see ``SACConfig.update_schedule``).

Randomness: one seed per agent, split with ``numpy.random.SeedSequence(seed).spawn`` into
the network initialisation, the policy noise of gradient steps, the policy noise of
exploration actions (torch generators), the buffer's batch sampling and the uniform random
actions (numpy generators). Same seed and same transitions give bit-identical weights.

This module imports neither Ray nor gRPC and has no side effect but
``torch.set_num_threads`` (see ``SACConfig.num_threads``).
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from student_worker.sac.config import SACConfig, resolve_precision
from student_worker.sac.networks import QEnsemble, SquashedGaussianActor
from student_worker.sac.replay_buffer import Batch, ReplayBuffer

__all__ = ["SACAgent"]

_STATE_FORMAT = 1


def _torch_seed(seq: np.random.SeedSequence) -> int:
    return int(seq.generate_state(1, dtype=np.uint64)[0])


def _adam(params: Sequence[Tensor], lr: float, device: torch.device) -> torch.optim.Adam:
    # The fused kernel (one pass over all tensors) exists for CPU and CUDA.
    return torch.optim.Adam(params, lr=lr, fused=device.type in ("cpu", "cuda"))


class SACAgent:
    """SAC with a squashed Gaussian policy, twin Q critics and target critics.

    Args:
        obs_dim: observation size (a flat float vector).
        act_dim: action size.
        action_low, action_high: bounds of the environment's action box; the policy acts
            in [-1, 1] and actions are mapped affinely to the box.
        config: hyper-parameters (defaults: the paper's).
        seed: the only seed; every stream of randomness is derived from it.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        action_low: Sequence[float] | np.ndarray,
        action_high: Sequence[float] | np.ndarray,
        config: SACConfig | None = None,
        seed: int = 0,
    ) -> None:
        # "auto" becomes the device's native precision here, once: the checkpoints then
        # record what was used, and a resumed run keeps it on any machine.
        self.config = config = resolve_precision(config if config is not None else SACConfig())
        if config.num_threads is not None:
            torch.set_num_threads(config.num_threads)
        self.obs_dim, self.act_dim, self.seed = obs_dim, act_dim, seed
        self.action_low = np.asarray(action_low, dtype=np.float64).reshape(act_dim)
        self.action_high = np.asarray(action_high, dtype=np.float64).reshape(act_dim)
        if not (np.all(np.isfinite(self.action_low)) and np.all(np.isfinite(self.action_high))):
            raise ValueError("SAC needs a bounded action box")
        if not np.all(self.action_high > self.action_low):
            raise ValueError("action_high must exceed action_low in every dimension")
        self._act_scale = 0.5 * (self.action_high - self.action_low)
        self._act_center = 0.5 * (self.action_high + self.action_low)

        self.device = torch.device(config.device)
        self.compute_dtype = torch.bfloat16 if config.precision == "bf16" else torch.float32
        if config.precision == "bf16":
            from student_worker.hardware import bf16_is_native, describe

            if not bf16_is_native(config.device):
                warnings.warn(
                    f"precision='bf16' on {describe(config.device)}: without native bf16 "
                    "units the gradient steps run 2-3x slower than fp32",
                    RuntimeWarning,
                    stacklevel=2,
                )

        streams = np.random.SeedSequence(seed).spawn(5)
        init_seq, update_seq, act_seq, sample_seq, explore_seq = streams
        init_gen = torch.Generator().manual_seed(_torch_seed(init_seq))
        self._update_gen = torch.Generator(self.device).manual_seed(_torch_seed(update_seq))
        self._act_gen = torch.Generator(self.device).manual_seed(_torch_seed(act_seq))
        self._sample_rng = np.random.default_rng(sample_seq)
        self._explore_rng = np.random.default_rng(explore_seq)

        hidden = config.hidden_sizes
        # Built on the CPU from the CPU generator, so that a seed gives the same initial
        # weights on every device.
        self.actor = SquashedGaussianActor(
            obs_dim, act_dim, hidden, config.log_std_bounds, init_gen
        ).to(self.device)
        self.critic = QEnsemble(obs_dim + act_dim, hidden, init_gen).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self._critic_params: list[Tensor] = list(self.critic.parameters())
        self._target_params: list[Tensor] = list(self.critic_target.parameters())

        self.actor_optim = _adam(list(self.actor.parameters()), config.lr, self.device)
        self.critic_optim = _adam(list(self.critic.parameters()), config.lr, self.device)
        self.target_entropy = (
            float(config.target_entropy) if config.target_entropy is not None else -float(act_dim)
        )
        self.log_alpha: Tensor | None = None
        self.alpha_optim: torch.optim.Adam | None = None
        if config.auto_entropy:
            self.log_alpha = torch.tensor(
                math.log(config.ent_coef), device=self.device, requires_grad=True
            )
            self.alpha_optim = _adam([self.log_alpha], config.lr, self.device)

        self.buffer = ReplayBuffer(obs_dim, act_dim, config.buffer_size)
        self.env_steps = 0
        """Transitions observed (the exploration schedule's clock)."""
        self.grad_steps = 0
        """Gradient steps done."""
        self.episode_steps = 0
        """Transitions observed in the current episode (for ``"episode_end"`` updates)."""
        self._metrics: dict[str, Tensor] = {}

    # -- acting -------------------------------------------------------------------------

    @property
    def alpha(self) -> float:
        """The current entropy coefficient."""
        if self.log_alpha is None:
            return self.config.ent_coef
        return float(self.log_alpha.detach().exp())

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """An action in the environment's box for one observation.

        ``deterministic=True`` is the test-time action ``tanh(mean(s))``. Otherwise it is
        an exploration action: uniform during the first ``random_steps`` observed
        transitions, then a sample of the policy.
        """
        if not deterministic and self.env_steps < self.config.random_steps:
            unit = self._explore_rng.uniform(-1.0, 1.0, size=self.act_dim)
        else:
            with torch.inference_mode():
                o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(1, -1)
                if deterministic:
                    a = self.actor.deterministic(o)
                else:
                    a = self.actor.explore(o, self._act_gen)
                unit = a[0].cpu().numpy().astype(np.float64)
        return self._act_center + self._act_scale * unit

    def values(self, observations: np.ndarray) -> np.ndarray:
        """The critic's value of each observation (one per row) under the current policy:
        ``min_k Q_k(s, tanh(mean(s)))``, the twin critics at the policy's deterministic
        action, in fp32. What a teacher that learns from value estimates asks for (the
        Self-Paced teacher's ``V(s_0)``; SAC here has no state-value network). Uses no
        random stream, so asking does not change what the agent does next."""
        with torch.inference_mode():
            o = torch.as_tensor(
                np.asarray(observations, dtype=np.float32).reshape(-1, self.obs_dim),
                device=self.device,
            )
            q = self.critic(torch.cat((o, self.actor.deterministic(o)), dim=1)).amin(0)
            return q.float().cpu().numpy().astype(np.float64)

    # -- learning -----------------------------------------------------------------------

    def observe(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool = False,
    ) -> int:
        """Store one transition and run the gradient steps now due; returns how many ran.

        ``terminated``: ``next_obs`` is terminal (no bootstrapping). ``truncated``: the
        episode was cut by a time limit; it only marks the episode's end for the
        ``"episode_end"`` schedule.
        """
        cfg = self.config
        unit = (np.asarray(action, dtype=np.float64) - self._act_center) / self._act_scale
        self.buffer.add(obs, np.clip(unit, -1.0, 1.0), reward, next_obs, terminated)
        self.env_steps += 1
        self.episode_steps += 1
        n = 0
        if cfg.update_schedule == "interleaved":
            n = cfg.gradient_steps if self.env_steps % cfg.train_freq == 0 else 0
        elif terminated or truncated:
            n = -(-self.episode_steps // cfg.train_freq)  # ceil(L / train_freq)
        if terminated or truncated:
            self.episode_steps = 0
        if len(self.buffer) < max(cfg.update_after, 1):
            n = 0
        for _ in range(n):
            self.update()
        return n

    def update(self) -> None:
        """One SAC gradient step on a batch sampled from the replay buffer."""
        cfg = self.config
        dt = self.compute_dtype
        b = self.buffer.sample(cfg.batch_size, self._sample_rng)
        if self.device.type != "cpu":
            b = b.to(self.device)
        alpha: Tensor | float = (
            self.log_alpha.detach().exp() if self.log_alpha is not None else cfg.ent_coef
        )
        # One differentiable cast of the actor serves its two passes (the actor does not
        # change before its own step); the critics are cast again after their step.
        actor_layers = self.actor.cast(dt)

        y = self.soft_target(b, alpha, actor_layers)
        q = self.critic(b.obs_act, self.critic.cast(dt))
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optim.step()

        a_pi, logp = self.actor.sample(b.obs, self._update_gen, actor_layers)
        frozen_critic = self.critic.cast(dt, detach=True)
        q_pi = self.critic(torch.cat((b.obs, a_pi), dim=1), frozen_critic).amin(0)
        actor_loss = (alpha * logp - q_pi).mean()
        self.actor_optim.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optim.step()

        metrics = {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach()}
        if self.log_alpha is not None and self.alpha_optim is not None:
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.alpha_optim.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optim.step()
            metrics["alpha_loss"] = alpha_loss.detach()

        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, 1.0 - cfg.polyak)
        self.grad_steps += 1
        self._metrics = metrics

    @torch.no_grad()
    def soft_target(
        self,
        b: Batch,
        alpha: Tensor | float,
        actor_layers: Sequence[tuple[Tensor, Tensor]] | None = None,
    ) -> Tensor:
        """``y = r + gamma (1 - terminated) (min_k Q_targ_k(s', a') - alpha log pi(a'|s'))``.

        Draws ``a' ~ pi(.|s')`` from the update generator. Only ``terminated`` cancels the
        bootstrap: a truncated transition is stored as non-terminal.
        """
        dt = self.compute_dtype
        if actor_layers is None:
            actor_layers = self.actor.cast(dt)
        next_a, next_logp = self.actor.sample(b.next_obs, self._update_gen, actor_layers)
        target_layers = self.critic_target.cast(dt)
        q_next = self.critic_target(torch.cat((b.next_obs, next_a), dim=1), target_layers)
        soft_value = q_next.amin(0) - alpha * next_logp
        return b.reward + self.config.gamma * (1.0 - b.terminated) * soft_value

    def metrics(self) -> dict[str, float]:
        """Losses of the last gradient step and the current alpha."""
        out = {k: float(v) for k, v in self._metrics.items()}
        out["alpha"] = self.alpha
        return out

    # -- state --------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything but the replay buffer, as torch/numpy plain data.

        Keys: ``format``, ``config`` (``SACConfig.to_dict()``), ``obs_dim``, ``act_dim``,
        ``action_low``, ``action_high``, ``seed``; network state dicts ``actor``,
        ``critic``, ``critic_target``, ``log_alpha`` (tensor or None); optimiser state dicts
        ``actor_optim``, ``critic_optim``, ``alpha_optim`` (or None); ``torch_rng``
        (``update`` and ``act`` generator states); ``numpy_rng`` (``sample`` and
        ``explore`` bit-generator states); ``counters`` (``env_steps``, ``grad_steps``,
        ``episode_steps``, ``buffer_added``).
        """
        return {
            "format": _STATE_FORMAT,
            "config": self.config.to_dict(),
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_low": self.action_low.tolist(),
            "action_high": self.action_high.tolist(),
            "seed": self.seed,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": None if self.log_alpha is None else self.log_alpha.detach().clone(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "alpha_optim": None if self.alpha_optim is None else self.alpha_optim.state_dict(),
            "torch_rng": {
                "update": self._update_gen.get_state(),
                "act": self._act_gen.get_state(),
            },
            "numpy_rng": {
                "sample": self._sample_rng.bit_generator.state,
                "explore": self._explore_rng.bit_generator.state,
            },
            "counters": {
                "env_steps": self.env_steps,
                "grad_steps": self.grad_steps,
                "episode_steps": self.episode_steps,
                "buffer_added": self.buffer.added,
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (the replay buffer is restored separately)."""
        if state.get("format") != _STATE_FORMAT:
            raise ValueError(f"unsupported SAC state format {state.get('format')!r}")
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ValueError(
                f"state is for obs/act dims {(state['obs_dim'], state['act_dim'])}, "
                f"agent has {(self.obs_dim, self.act_dim)}"
            )
        self.load_weights_from_state(state)
        if (state["log_alpha"] is None) != (self.log_alpha is None):
            raise ValueError("auto_entropy differs between the state and this agent")
        if self.log_alpha is not None:
            with torch.no_grad():
                self.log_alpha.copy_(state["log_alpha"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        if self.alpha_optim is not None:
            self.alpha_optim.load_state_dict(state["alpha_optim"])
        self._update_gen.set_state(state["torch_rng"]["update"])
        self._act_gen.set_state(state["torch_rng"]["act"])
        self._sample_rng.bit_generator.state = state["numpy_rng"]["sample"]
        self._explore_rng.bit_generator.state = state["numpy_rng"]["explore"]
        c = state["counters"]
        self.env_steps = int(c["env_steps"])
        self.grad_steps = int(c["grad_steps"])
        self.episode_steps = int(c["episode_steps"])

    def load_weights_from_state(self, state: dict[str, Any]) -> None:
        """Copy the four networks' weights (actor, critics, target critics) only."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
