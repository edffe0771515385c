"""SAC training speed at the paper's settings, beside Stable-Baselines3's SAC, one CPU thread.

Both learners train on ``BipedalWalker-v3`` (obs 24, act 4) with the paper's settings:
(400, 300) ReLU networks, Adam 1e-3, batches of 1000, entropy coefficient 0.005, gamma
0.99, polyak 0.995 (SB3 ``tau=0.005``), a 2M replay buffer, one gradient step every 10
environment steps (ours: ``update_schedule="interleaved"``, SB3: ``train_freq=10,
gradient_steps=1``). Each learner first collects ``--prefill`` uniform-random steps (SB3:
``learning_starts``), so that every timed step is in the training phase.

Two timings per learner:

* *training*: wall time of ``10 * --cycles`` environment steps with their
  ``--cycles`` gradient steps (acting, env stepping, storing, updating), reported as
  gradient steps/s and env steps/s;
* *update only*: ``--cycles`` bare gradient steps (ours ``agent.update()``, SB3
  ``model.train(gradient_steps=1)``), in ms per step.

Measurements are interleaved: each round times every learner once, in an order rotated
from round to round. The table reports each learner's best round (the least disturbed by
neighbours on a shared machine, as ``timeit`` advises) and the ratios of those bests to
SB3's; the median over rounds of the same-round ratios is printed below it as a check.
Targets (issue 4): fp32 at least 1.3x SB3's gradient steps/s (aim 1.5x), bf16 at least
2.5x (aim 4x).

    python benchmarks/sac_speed.py [--rounds 9] [--cycles 20] [--prefill 2000]
        [--precisions fp32,bf16] [--no-sb3] [--no-heap-tuning]

Needs the ``bench`` extra (``pip install stable-baselines3==2.9.2``) for the reference.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

from student_worker.heap import retain_freed_heap
from student_worker.sac_config import SACConfig
from student_worker.sac_loop import agent_for_env, train
from teacher_service.threads import limit_threads

ENV_ID = "BipedalWalker-v3"
REFERENCE = "sb3 fp32"
TARGETS = {"fp32": (1.3, 1.5), "bf16": (2.5, 4.0)}


@dataclass
class Learner:
    """A learner kept alive across rounds, with its two timed actions."""

    label: str
    run_training: Callable[[int], None]  # env steps, gradient steps included
    run_updates: Callable[[int], None]  # bare gradient steps
    training_s: list[float] = field(default_factory=list)
    update_s: list[float] = field(default_factory=list)


def ours(precision: str, prefill: int, seed: int) -> Learner:
    config = SACConfig(
        precision=precision,  # type: ignore[arg-type]
        update_schedule="interleaved",
        random_steps=prefill,
        update_after=prefill,
    )
    env = gym.make(ENV_ID)
    agent = agent_for_env(env, config=config, seed=seed)
    train(env, agent, prefill, seed=seed)
    state: dict[str, Any] = {"first": True}

    def run_training(steps: int) -> None:
        train(env, agent, steps, seed=seed if state.pop("first", False) else None)

    def run_updates(n: int) -> None:
        for _ in range(n):
            agent.update()

    return Learner(f"ours {precision}", run_training, run_updates)


def sb3(prefill: int, seed: int) -> Learner:
    import torch
    from stable_baselines3 import SAC

    model = SAC(
        "MlpPolicy",
        gym.make(ENV_ID),
        learning_rate=1e-3,
        buffer_size=2_000_000,
        learning_starts=prefill,
        batch_size=1000,
        tau=0.005,
        gamma=0.99,
        train_freq=10,
        gradient_steps=1,
        ent_coef=0.005,
        policy_kwargs={"net_arch": [400, 300]},
        device="cpu",
        seed=seed,
        verbose=0,
    )
    model.learn(total_timesteps=prefill)
    torch.set_num_threads(1)  # SB3 may have touched it while building

    def run_training(steps: int) -> None:
        model.learn(total_timesteps=steps, reset_num_timesteps=False)

    def run_updates(n: int) -> None:
        model.train(gradient_steps=n, batch_size=1000)

    return Learner(REFERENCE, run_training, run_updates)


def _timed(fn: Callable[[int], None], n: int) -> float:
    start = time.perf_counter()
    fn(n)
    return time.perf_counter() - start


def env_step_rate(steps: int, seed: int) -> float:
    """Uniform-random env steps per second (resets included): the floor set by the env."""
    env = gym.make(ENV_ID)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--cycles", type=int, default=20, help="gradient steps per timing")
    parser.add_argument("--prefill", type=int, default=2000)
    parser.add_argument("--precisions", default="fp32,bf16")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--no-heap-tuning", action="store_true")
    args = parser.parse_args(argv)

    limit_threads(1)
    heap = False if args.no_heap_tuning else retain_freed_heap()
    learners = [ours(p, args.prefill, args.seed) for p in args.precisions.split(",")]
    if not args.no_sb3:
        learners.append(sb3(args.prefill, args.seed))
    for learner in learners:  # warm-up: first-touch allocations, lazy init
        learner.run_training(50)
        learner.run_updates(3)

    ratios: dict[str, list[float]] = {x.label: [] for x in learners}
    update_ratios: dict[str, list[float]] = {x.label: [] for x in learners}
    for r in range(args.rounds):
        order = learners[r % len(learners) :] + learners[: r % len(learners)]
        for learner in order:
            learner.training_s.append(_timed(learner.run_training, 10 * args.cycles))
            learner.update_s.append(_timed(learner.run_updates, args.cycles))
        ref = next((x for x in learners if x.label == REFERENCE), None)
        for learner in learners:
            if ref is not None:
                ratios[learner.label].append(ref.training_s[-1] / learner.training_s[-1])
                update_ratios[learner.label].append(ref.update_s[-1] / learner.update_s[-1])
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)

    env_rate = env_step_rate(3000, args.seed)
    ref = next((x for x in learners if x.label == REFERENCE), None)
    print(
        f"\nSAC on {ENV_ID}, paper settings (batch 1000, (400, 300), one gradient step per 10 "
        f"env steps), 1 thread; best of {args.rounds} rounds x {args.cycles} gradient steps; "
        f"glibc heap retained: {heap}\n"
    )
    header = (
        f"| {'learner':<9} | grad steps/s | env steps/s | update ms | "
        f"x SB3 (training) | x SB3 (update) |"
    )
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    best_ratio: dict[str, float] = {}
    for x in learners:
        train_s, update_s = min(x.training_s), min(x.update_s)
        t_ratio = u_ratio = "-"
        if ref is not None:
            best_ratio[x.label] = min(ref.training_s) / train_s
            t_ratio = f"{best_ratio[x.label]:.2f}"
            u_ratio = f"{min(ref.update_s) / update_s:.2f}"
        print(
            f"| {x.label:<9} | {args.cycles / train_s:12.1f} | {10 * args.cycles / train_s:11.0f} "
            f"| {1e3 * update_s / args.cycles:9.2f} | {t_ratio:>16} | {u_ratio:>14} |"
        )
    print(f"\n{ENV_ID} alone, random actions: {env_rate:.0f} env steps/s")
    if ref is None:
        return 0
    print("median over rounds of the same-round ratios (training / update):")
    for x in learners:
        if x is not ref:
            print(
                f"  {x.label}: {statistics.median(ratios[x.label]):.2f}x / "
                f"{statistics.median(update_ratios[x.label]):.2f}x"
            )
    for x in learners:
        precision = x.label.split()[-1]
        if x is ref or precision not in TARGETS:
            continue
        need, aim = TARGETS[precision]
        got = best_ratio[x.label]
        verdict = "meets the aim" if got >= aim else "meets the target" if got >= need else "BELOW"
        print(f"{x.label}: {got:.2f}x SB3 (target {need}x, aim {aim}x): {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
