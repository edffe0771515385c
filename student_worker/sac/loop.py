"""Environment loops around a :class:`~student_worker.sac.agent.SACAgent`.

The agent owns the exploration schedule (uniform actions first, then the policy) and the
gradient-step schedule (``SACConfig.update_schedule``); these helpers only drive a
Gymnasium environment: reset, act, step, hand the transition to the agent, and keep
``terminated`` (no bootstrap) apart from ``truncated`` (time limit: bootstrap).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from student_worker.sac.agent import SACAgent

__all__ = ["EpisodeResult", "agent_for_env", "evaluate", "run_episode", "train"]


@dataclass(frozen=True)
class EpisodeResult:
    """One episode's undiscounted return and length."""

    episode_return: float
    length: int
    terminated: bool
    """True when the episode ended in a terminal state (not by time limit or budget)."""
    initial_observation: tuple[float, ...] = field(default=(), compare=False)
    """The observation ``reset`` returned, flattened (a teacher that learns from value
    estimates asks for the values of these)."""


def agent_for_env(env: gym.Env[Any, Any], **kwargs: Any) -> SACAgent:
    """A :class:`SACAgent` sized for ``env``'s flat Box observation and action spaces."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or not isinstance(act_space, gym.spaces.Box):
        raise TypeError("SAC needs Box observation and action spaces")
    return SACAgent(
        int(np.prod(obs_space.shape)),
        int(np.prod(act_space.shape)),
        act_space.low.reshape(-1),
        act_space.high.reshape(-1),
        **kwargs,
    )


def run_episode(
    env: gym.Env[Any, Any],
    agent: SACAgent,
    *,
    learn: bool = True,
    deterministic: bool = False,
    options: Mapping[str, Any] | None = None,
    seed: int | None = None,
    max_steps: int | None = None,
) -> EpisodeResult:
    """Play one episode from ``env.reset(seed=seed, options=options)``.

    ``learn=True`` hands every transition to :meth:`SACAgent.observe` (which also runs the
    gradient steps that fall due); ``learn=False`` with ``deterministic=True`` is a test
    episode. ``max_steps`` cuts the episode (counted as truncated for the schedule).
    """
    obs, _ = env.reset(seed=seed, options=dict(options) if options is not None else None)
    initial = tuple(np.asarray(obs, dtype=np.float64).ravel().tolist())
    total, length = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        action = agent.act(obs, deterministic=deterministic)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        length += 1
        if max_steps is not None and length >= max_steps:
            truncated = True
        total += float(reward)
        if learn:
            agent.observe(obs, action, float(reward), next_obs, terminated, truncated)
        obs = next_obs
    return EpisodeResult(total, length, bool(terminated), initial)


def train(
    env: gym.Env[Any, Any],
    agent: SACAgent,
    steps: int,
    *,
    seed: int | None = None,
    options: Mapping[str, Any] | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Run ``steps`` environment steps of training, episode after episode.

    ``seed`` seeds the first reset only (Gymnasium's convention: later resets continue the
    environment's own RNG). The last episode is cut when the budget runs out; like a
    truncation, that cut bootstraps. Returns the finished episodes.
    """
    results: list[EpisodeResult] = []
    done_steps = 0
    first = True
    while done_steps < steps:
        result = run_episode(
            env,
            agent,
            options=options,
            seed=seed if first else None,
            max_steps=steps - done_steps,
        )
        first = False
        done_steps += result.length
        results.append(result)
        if on_episode is not None:
            on_episode(result)
    return results


def evaluate(
    env: gym.Env[Any, Any],
    agent: SACAgent,
    episodes: int,
    *,
    seed: int | None = None,
    options: Mapping[str, Any] | None = None,
) -> list[float]:
    """Returns of ``episodes`` test episodes with the deterministic policy ``tanh(mean)``.

    Nothing is stored and no gradient step runs. Episode ``i`` resets with seed
    ``seed + i`` when a seed is given, so evaluations are repeatable.
    """
    return [
        run_episode(
            env,
            agent,
            learn=False,
            deterministic=True,
            options=options,
            seed=None if seed is None else seed + i,
        ).episode_return
        for i in range(episodes)
    ]
