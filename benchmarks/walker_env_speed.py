"""Steps per second of ``StumpTracks-v0`` beside Gymnasium's ``BipedalWalker-v3``.

Both are made with ``gymnasium.make`` (same wrappers) and driven by seeded uniform random
actions; episode resets are part of the timed loop, as in training. StumpTracks runs both
walkers on an easy, a middle and a hard task. Measurements are interleaved: every round
times each configuration once, in an order rotated from round to round, and the ratio is
taken against the reference measured in the same round, so a busy neighbour on the shared
machine slows both sides of a ratio. The table shows medians over rounds. Target (issue 4):
StumpTracks at least 0.9x the reference.

    python benchmarks/walker_env_speed.py [--rounds 7] [--steps 3000] [--seed 0]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
from teacher_service.threads import limit_threads

REFERENCE = "BipedalWalker-v3"
TARGET_RATIO = 0.9
TASKS = ((0.0, 6.0), (1.5, 3.0), (3.0, 0.5))  # easy, middle, hard (stump_height, spacing)


@dataclass
class Config:
    """One environment to time, kept alive across rounds."""

    label: str
    walker: str
    task: tuple[float, float] | None
    env: Any
    rng: np.random.Generator
    steps_per_s: list[float] = field(default_factory=list)
    ratios: list[float] = field(default_factory=list)
    episodes: int = 0


def make_configs(seed: int) -> list[Config]:
    seeds = np.random.SeedSequence(seed).spawn(1 + 2 * len(TASKS))
    specs: list[tuple[str, str, tuple[float, float] | None]] = [(REFERENCE, "-", None)]
    specs += [("StumpTracks-v0", w, task) for w in ("default", "short") for task in TASKS]
    configs = []
    for (env_id, walker, task), seq in zip(specs, seeds, strict=True):
        kwargs: dict[str, Any] = {} if task is None else {"walker": walker}
        env = gym.make(env_id, **kwargs)
        options = None if task is None else {"stump_height": task[0], "stump_spacing": task[1]}
        env_seed, action_seed = seq.generate_state(2)
        env.reset(seed=int(env_seed), options=options)
        configs.append(Config(env_id, walker, task, env, np.random.default_rng(action_seed)))
    return configs


def time_steps(config: Config, steps: int) -> float:
    """Run ``steps`` random-action steps (resets included); return steps per second."""
    env, rng = config.env, config.rng
    actions = rng.uniform(-1.0, 1.0, size=(steps, 4)).astype(np.float32)  # drawn untimed
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()  # StumpTracks keeps its task across resets
            config.episodes += 1
    return steps / (time.perf_counter() - start)


def run(rounds: int, steps: int, seed: int) -> list[Config]:
    configs = make_configs(seed)
    for config in configs:  # warm-up: first-call checks of the wrappers, caches
        time_steps(config, min(steps, 200))
        config.episodes = 0
    for r in range(rounds):
        shift = r % len(configs)
        for config in configs[shift:] + configs[:shift]:
            config.steps_per_s.append(time_steps(config, steps))
        reference = configs[0].steps_per_s[-1]
        for config in configs:
            config.ratios.append(config.steps_per_s[-1] / reference)
    return configs


def format_table(configs: list[Config], rounds: int, steps: int) -> str:
    header = (
        f"{'env':<18} {'walker':<8} {'task (h, s)':<12} {'steps/s':>8} "
        f"{'min..max':>15} {'episodes':>8} {'ratio':>6}"
    )
    lines = [header, "-" * len(header)]
    for c in configs:
        task = "-" if c.task is None else f"({c.task[0]:g}, {c.task[1]:g})"
        spread = f"{min(c.steps_per_s):,.0f}..{max(c.steps_per_s):,.0f}"
        lines.append(
            f"{c.label:<18} {c.walker:<8} {task:<12} {statistics.median(c.steps_per_s):>8,.0f} "
            f"{spread:>15} {c.episodes:>8} {statistics.median(c.ratios):>5.2f}x"
        )
    worst = min(statistics.median(c.ratios) for c in configs[1:])
    verdict = "meets" if worst >= TARGET_RATIO else "BELOW"
    lines.append(
        f"\nmedians over {rounds} interleaved rounds of {steps} steps; ratio = median of the "
        f"per-round ratios to {REFERENCE}.\nworst StumpTracks ratio {worst:.2f}x: {verdict} "
        f"the {TARGET_RATIO:.1f}x target."
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=7, help="interleaved rounds (7)")
    parser.add_argument("--steps", type=int, default=3000, help="steps per env per round (3000)")
    parser.add_argument("--seed", type=int, default=0, help="seeds envs and actions (0)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.steps < 1:
        parser.error("--rounds and --steps must be >= 1")
    limit_threads(1)
    configs = run(args.rounds, args.steps, args.seed)
    print(format_table(configs, args.rounds, args.steps))
    for c in configs:
        c.env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
