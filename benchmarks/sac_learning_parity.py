"""Learning parity of our SAC with Stable-Baselines3's on benchmarks with published results.

Three stages, each a set of independent runs (variant x seed) with RL Zoo's tuned SAC
settings, applied identically to both libraries (``STAGES`` below):

* ``pendulum``: Gymnasium's ``Pendulum-v1``; (256, 256), lr 1e-3, batch 256, gamma 0.99,
  tau 0.005, one gradient step per env step, automatic entropy, 20k steps, 3 seeds;
  deterministic test return every 2k steps on 10 episodes.
* ``walker``: ``BipedalWalker-v3``; (400, 300), batch 256, buffer 300k, lr 7.3e-4, gamma
  0.98, tau 0.02, 64 gradient steps every 64 env steps, 10k learning starts (uniform
  random actions until then), automatic entropy; 2 seeds, evaluated every 15k steps on
  5 episodes. (RL Zoo adds gSDE with ``log_std_init=-3`` for this env; neither library
  uses it here, so that both run plain SAC.)
* ``stumps``: ours, the ``walker`` settings on ``StumpTracks-v0`` with a flat task
  (stump height 0, spacing 6), one seed per walker body (default, short), shown beside
  ours on BipedalWalker-v3 (the default body is that walker, on flatter ground). SB3 runs
  the short body too (``sb3-short``): the short legs make it the slowest to learn, and
  the same budget in the reference library tells our SAC from the body.

Variants: ``sb3`` (the reference), ``ours-fp32``, and ``ours-bf16`` where bf16 is native
(AMX / AVX512-BF16 on the CPU, or ``--device cuda``; see :mod:`student_worker.hardware`).
Every evaluation uses the same protocol for both libraries: ``n`` episodes of the
deterministic policy on a separate env, episode ``i`` reset with seed ``90_000 + i``.

Resumable: stop it at any moment and run the same command again. Each run checkpoints
after every evaluation into ``--state`` (not committed: replay buffers) and rewrites its
curve ``OUT/runs/<stage>.<variant>.s<seed>.json`` (committed as it grows). Ours
checkpoints at the first episode end after an evaluation, with every episode reset from
a seed derived from the run's seed, so a resumed run of ours is bit-identical to an
uninterrupted one. SB3 checkpoints with its own ``save`` / ``save_replay_buffer``, which
keep neither the env's episode nor the RNG streams: a resumed SB3 run restarts its
current episode and is the same in distribution, not bit for bit.

At the end (and with ``--report``) it writes ``OUT/summary.md`` (per stage: mean ± std
per variant at each checkpoint, Welch's t-test of each variant against SB3, the CPU
model and its bf16 features, wall time per run) and ``OUT/<stage>.png`` (curves side by
side). Runs go to ``--jobs`` processes of one thread each.

    python benchmarks/sac_learning_parity.py [--stages pendulum,walker,stumps] [--jobs 1]
        [--runs 'walker.*.s1,stumps.*']
        [--out benchmarks/parity] [--state runs/sac_parity_state] [--device cpu]
        [--report] [--smoke]

Needs the ``bench`` extra (``pip install -e '.[bench]'``) for the SB3 reference.
"""

from __future__ import annotations

import argparse
import fcntl
import fnmatch
import json
import math
import multiprocessing as mp
import os
import platform
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

EVAL_SEED = 90_000
REFERENCE = "sb3"


@dataclass(frozen=True)
class Stage:
    """One benchmark: an env, the shared hyper-parameters, the budget and the variants."""

    name: str
    env_id: str
    steps: int
    eval_every: int
    eval_episodes: int
    seeds: tuple[int, ...]
    hidden: tuple[int, ...]
    lr: float
    batch_size: int
    buffer_size: int
    gamma: float
    tau: float
    train_freq: int
    gradient_steps: int
    learning_starts: int
    variants: tuple[str, ...] = ("sb3", "ours-fp32", "ours-bf16")
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    task: dict[str, float] | None = None
    """``reset(options=...)`` of every episode (StumpTracks), or None."""
    seed_per_variant: dict[str, tuple[int, ...]] = field(default_factory=dict)
    baseline: tuple[str, str] | None = None
    """(stage, variant) whose runs the table and plot show beside this stage's: the
    stumps stage has no SB3 runs and is held against ours on BipedalWalker-v3."""


STAGES: dict[str, Stage] = {
    "pendulum": Stage(
        "pendulum", "Pendulum-v1", steps=20_000, eval_every=2_000, eval_episodes=10,
        seeds=(0, 1, 2), hidden=(256, 256), lr=1e-3, batch_size=256, buffer_size=1_000_000,
        gamma=0.99, tau=0.005, train_freq=1, gradient_steps=1, learning_starts=100,
    ),
    "walker": Stage(
        "walker", "BipedalWalker-v3", steps=150_000, eval_every=15_000, eval_episodes=5,
        seeds=(0, 1), hidden=(400, 300), lr=7.3e-4, batch_size=256, buffer_size=300_000,
        gamma=0.98, tau=0.02, train_freq=64, gradient_steps=64, learning_starts=10_000,
    ),
    "stumps": Stage(
        "stumps", "StumpTracks-v0", steps=150_000, eval_every=15_000, eval_episodes=5,
        seeds=(0,), hidden=(400, 300), lr=7.3e-4, batch_size=256, buffer_size=300_000,
        gamma=0.98, tau=0.02, train_freq=64, gradient_steps=64, learning_starts=10_000,
        # SB3 on the short body too: a diagnostic, since that body learns the slowest.
        variants=("ours-fp32-default", "ours-fp32-short", "sb3-short"),
        task={"stump_height": 0.0, "stump_spacing": 6.0},
        baseline=("walker", "ours-fp32"),
    ),
}  # fmt: skip


def smoke(stage: Stage) -> Stage:
    """A tiny version of a stage, to check the machinery (tests, ``--smoke``)."""
    return replace(
        stage,
        steps=600,
        eval_every=300,
        eval_episodes=1,
        seeds=stage.seeds[:1],
        hidden=(16, 16),
        buffer_size=2_000,
        learning_starts=100,
        train_freq=min(stage.train_freq, 8),
        gradient_steps=min(stage.gradient_steps, 8),
    )


# -- one run -------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunSpec:
    stage: Stage
    variant: str
    seed: int
    out: str
    state: str
    device: str = "cpu"

    @property
    def key(self) -> str:
        return f"{self.stage.name}.{self.variant}.s{self.seed}"


def make_env(stage: Stage, variant: str) -> gym.Env[Any, Any]:
    kwargs = dict(stage.env_kwargs)
    if stage.env_id == "StumpTracks-v0":
        import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)

        kwargs["walker"] = variant.rsplit("-", 1)[-1]
    env = gym.make(stage.env_id, **kwargs)
    if stage.task is not None:
        # Kept across resets: SB3 resets its env without options.
        env.unwrapped.set_task(**stage.task)  # type: ignore[attr-defined]
    return env


def is_sb3(variant: str) -> bool:
    """``sb3`` or ``sb3-<walker body>``: Stable-Baselines3's SAC; every other variant is ours."""
    return variant.split("-", 1)[0] == REFERENCE


def evaluate(stage: Stage, variant: str, act: Any) -> float:
    """Mean return of ``eval_episodes`` deterministic episodes, seeds ``EVAL_SEED + i``.

    A fresh env per evaluation: Gymnasium's BipedalWalker keeps one Box2D world across
    resets, so an episode depends slightly on the episodes the env ran before.
    """
    env = make_env(stage, variant)
    returns = []
    for i in range(stage.eval_episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i, options=stage.task)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def our_config(stage: Stage, variant: str, device: str) -> Any:
    from student_worker.sac.config import SACConfig

    return SACConfig(
        hidden_sizes=stage.hidden,
        lr=stage.lr,
        batch_size=stage.batch_size,
        buffer_size=stage.buffer_size,
        gamma=stage.gamma,
        polyak=1.0 - stage.tau,
        auto_entropy=True,
        ent_coef=1.0,  # SB3's "auto" starts alpha at 1
        random_steps=stage.learning_starts,
        update_after=stage.learning_starts,
        update_schedule="interleaved",
        train_freq=stage.train_freq,
        gradient_steps=stage.gradient_steps,
        precision="bf16" if "bf16" in variant else "fp32",
        device=device,
    )


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _commit_dir(tmp: Path, final: Path) -> None:
    old = final.with_name(final.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def _load_progress(path: Path, spec: RunSpec) -> dict[str, Any]:
    if path.exists():
        return dict(json.loads(path.read_text()))
    return {
        "stage": spec.stage.name,
        "variant": spec.variant,
        "seed": spec.seed,
        "env": spec.stage.env_id,
        "task": spec.stage.task,
        "settings": asdict(spec.stage),
        "evals": [],  # [env steps, mean test return]
        "episodes": [],  # [env steps at the episode's end, training return]
        "wall_s": 0.0,
        "resumes": 0,
        "done": False,
    }


def run(spec: RunSpec) -> dict[str, Any]:
    """Train one run to its budget, resuming from its checkpoint if there is one."""
    from student_worker.hardware import describe
    from student_worker.heap import retain_freed_heap
    from teacher_service.threads import limit_threads

    limit_threads(1)
    retain_freed_heap()
    result_path = Path(spec.out) / "runs" / f"{spec.key}.json"
    result_path.parent.mkdir(parents=True, exist_ok=True)
    progress = _load_progress(result_path, spec)
    if progress["done"]:
        return progress
    Path(spec.state).mkdir(parents=True, exist_ok=True)
    with open(Path(spec.state) / f"{spec.key}.lock", "w") as lock:
        # Several benchmark processes may share one --state: each run trains in one of
        # them at a time, the others move on to the next run of their plan.
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"{spec.key}: running in another process, skipped", flush=True)
            return progress
        progress = _load_progress(result_path, spec)  # it may have finished meanwhile
        if progress["done"]:
            return progress
        progress["hardware"] = describe(spec.device)
        progress["torch_threads"] = 1
        ckpt = Path(spec.state) / spec.key
        train = _train_sb3 if is_sb3(spec.variant) else _train_ours
        train(spec, progress, ckpt, result_path)
    return progress


def _first_evaluation(spec: RunSpec, progress: dict[str, Any], steps: int, act: Any) -> None:
    """The evaluation at step 0 of a run that starts there. A run resumed from a checkpoint
    whose results file is gone cannot redo the evaluations before it: it says so (in the
    log and in the file) instead of scoring the resumed policy as step 0."""
    if progress["evals"]:
        return
    if steps == 0:
        progress["evals"].append([0, evaluate(spec.stage, spec.variant, act)])
        return
    progress["evaluations_lost_before"] = steps
    print(
        f"{spec.key}: resumed at {steps} steps without its results file: the evaluations "
        "before that are lost (they are in the log of the earlier session)",
        flush=True,
    )


def _save_progress(progress: dict[str, Any], path: Path, started: float, base: float) -> None:
    progress["wall_s"] = base + time.perf_counter() - started
    _write_json(path, progress)


def _train_ours(spec: RunSpec, progress: dict[str, Any], ckpt: Path, path: Path) -> None:
    from student_worker.sac.checkpoint import load_agent, save_agent
    from student_worker.sac.loop import agent_for_env

    stage = spec.stage
    env = make_env(stage, spec.variant)
    if (ckpt / "agent").exists():
        agent = load_agent(ckpt / "agent", device=spec.device)
        progress["resumes"] += 1
        # Evaluations after the checkpoint were redone by the resumed run.
        progress["evals"] = [e for e in progress["evals"] if e[0] <= agent.env_steps]
        progress["episodes"] = [e for e in progress["episodes"] if e[0] <= agent.env_steps]
        episodes = int(json.loads((ckpt / "episodes.json").read_text()))
    else:
        config = our_config(stage, spec.variant, spec.device)
        agent = agent_for_env(env, config=config, seed=spec.seed)
        progress.update(config=config.to_dict(), evals=[], episodes=[])
        episodes = 0
    started, base = time.perf_counter(), float(progress["wall_s"])

    def act_test(obs: np.ndarray) -> np.ndarray:
        return agent.act(obs, deterministic=True)

    _first_evaluation(spec, progress, agent.env_steps, act_test)
    while agent.env_steps < stage.steps:
        # Each episode's reset seed derives from (run seed, episode index): a resumed run
        # replays the same tracks and noise as an uninterrupted one.
        seed = int(np.random.SeedSequence(spec.seed, spawn_key=(episodes,)).generate_state(1)[0])
        obs, _ = env.reset(seed=seed, options=stage.task)
        total, done, evaluated = 0.0, False, False
        while not done and agent.env_steps < stage.steps:
            action = agent.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            agent.observe(obs, action, float(reward), next_obs, terminated, truncated)
            obs, total = next_obs, total + float(reward)
            if agent.env_steps % stage.eval_every == 0:
                progress["evals"].append([agent.env_steps, evaluate(stage, spec.variant, act_test)])
                evaluated = True
                _log(spec, progress)
        episodes += 1
        progress["episodes"].append([agent.env_steps, total])
        if evaluated or agent.env_steps >= stage.steps:
            tmp = ckpt.with_name(ckpt.name + ".tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
            save_agent(agent, tmp / "agent", include_buffer=True)
            (tmp / "episodes.json").write_text(json.dumps(episodes))
            _commit_dir(tmp, ckpt)
            progress["done"] = agent.env_steps >= stage.steps
            progress["grad_steps"] = agent.grad_steps
            _save_progress(progress, path, started, base)
            # A resumed run starts with a fresh env (see ``evaluate``): so does this one.
            env = make_env(stage, spec.variant)
    if progress["done"]:
        shutil.rmtree(ckpt, ignore_errors=True)  # the replay buffer is large


def _train_sb3(spec: RunSpec, progress: dict[str, Any], ckpt: Path, path: Path) -> None:
    import torch
    from stable_baselines3 import SAC

    stage = spec.stage
    env = make_env(stage, spec.variant)
    if (ckpt / "model.zip").exists():
        model = SAC.load(ckpt / "model.zip", env=env, device=spec.device)
        model.load_replay_buffer(ckpt / "buffer.pkl")
        progress["resumes"] += 1
        progress["evals"] = [e for e in progress["evals"] if e[0] <= model.num_timesteps]
    else:
        progress["evals"] = []
        model = SAC(
            "MlpPolicy",
            env,
            learning_rate=stage.lr,
            buffer_size=stage.buffer_size,
            learning_starts=stage.learning_starts,
            batch_size=stage.batch_size,
            tau=stage.tau,
            gamma=stage.gamma,
            train_freq=stage.train_freq,
            gradient_steps=stage.gradient_steps,
            ent_coef="auto",
            policy_kwargs={"net_arch": list(stage.hidden)},
            seed=spec.seed,
            device=spec.device,
            verbose=0,
        )
        progress["config"] = {"library": "stable-baselines3", "torch": torch.__version__}
    started, base = time.perf_counter(), float(progress["wall_s"])

    def act_test(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    _first_evaluation(spec, progress, model.num_timesteps, act_test)
    while model.num_timesteps < stage.steps:
        # SB3 collects whole ``train_freq`` rollouts, so a chunk may overshoot the next
        # evaluation point by up to ``train_freq - 1`` steps; the real count is recorded.
        target = min(stage.steps, (model.num_timesteps // stage.eval_every + 1) * stage.eval_every)
        model.learn(target - model.num_timesteps, reset_num_timesteps=False)
        progress["evals"].append([model.num_timesteps, evaluate(stage, spec.variant, act_test)])
        _log(spec, progress)
        tmp = ckpt.with_name(ckpt.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        model.save(tmp / "model.zip")
        model.save_replay_buffer(tmp / "buffer.pkl")
        _commit_dir(tmp, ckpt)
        progress["done"] = model.num_timesteps >= stage.steps
        _save_progress(progress, path, started, base)
    if progress["done"]:
        shutil.rmtree(ckpt, ignore_errors=True)


def _log(spec: RunSpec, progress: dict[str, Any]) -> None:
    steps, value = progress["evals"][-1]
    print(f"{spec.key}: {steps} steps, test return {value:.1f}", flush=True)


# -- report --------------------------------------------------------------------------------


def load_runs(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))]


def checkpoint_table(
    stage: Stage, runs: list[dict[str, Any]], baseline: Sequence[dict[str, Any]] = ()
) -> list[str]:
    """Markdown: mean ± std per variant at each evaluation, Welch's p against SB3; the
    ``baseline`` runs (see :attr:`Stage.baseline`) in a column of their own."""
    from orchestration.statistics import welch_p

    variants = [v for v in stage.variants if any(r["variant"] == v for r in runs)]
    # The k-th evaluation of every run sits at about k * eval_every steps (SB3 may overshoot).
    values: dict[str, list[list[float]]] = {}
    for v in variants:
        curves = [[e[1] for e in r["evals"]] for r in runs if r["variant"] == v]
        values[v] = curves
    if baseline and stage.baseline is not None:
        label = f"{stage.baseline[1]} on {STAGES[stage.baseline[0]].env_id}"
        values[label] = [[e[1] for e in r["evals"]] for r in baseline]
        variants.append(label)
    n_points = max(len(c) for cs in values.values() for c in cs)
    head = "| steps | " + " | ".join(variants) + " |"
    tests = [v for v in variants if v != REFERENCE and REFERENCE in variants]
    head += "".join(f" p({v} vs sb3) |" for v in tests)
    lines = [head, "|" + "---|" * (1 + len(variants) + len(tests))]
    for k in range(n_points):
        cells, samples = [], {}
        for v in variants:
            xs = [c[k] for c in values[v] if len(c) > k]
            samples[v] = xs
            if not xs:
                cells.append("")
            else:
                n = len(xs)
                total = len(values[v])
                shown = f"{np.mean(xs):.1f} ± {np.std(xs):.1f}"
                cells.append(shown if n == total else f"{shown} ({n}/{total})")
        pvals = []
        for v in tests:
            p = welch_p(samples[v], samples[REFERENCE])
            pvals.append("" if math.isnan(p) else f"{p:.2f}")
        row = f"| {k * stage.eval_every} | " + " | ".join(cells) + " |"
        row += "".join(f" {p} |" for p in pvals)
        lines.append(row)
    return lines


def plot(
    stage: Stage, runs: list[dict[str, Any]], path: Path, baseline: Sequence[dict[str, Any]] = ()
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    groups = [(v, f"C{i}", [r for r in runs if r["variant"] == v and r["evals"]])
              for i, v in enumerate(stage.variants)]  # fmt: skip
    if baseline and stage.baseline is not None:
        label = f"{stage.baseline[1]} on {STAGES[stage.baseline[0]].env_id}"
        groups.append((label, "0.45", [r for r in baseline if r["evals"]]))
    for v, color, group in groups:
        if not group:
            continue
        for r in group:
            e = np.array(r["evals"], dtype=float)
            ax.plot(e[:, 0], e[:, 1], color=color, lw=0.8, alpha=0.5)
        n = min(len(r["evals"]) for r in group)
        steps = np.array([e[0] for e in group[0]["evals"][:n]], dtype=float)
        curves = np.array([[r["evals"][k][1] for k in range(n)] for r in group], dtype=float)
        ax.plot(steps, curves.mean(0), color=color, lw=2.2, label=f"{v} (mean of {len(group)})")
        ax.fill_between(steps, curves.min(0), curves.max(0), color=color, alpha=0.15)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("deterministic test return")
    against = (
        "Stable-Baselines3"
        if stage.baseline is None
        else "ours on " + (STAGES[stage.baseline[0]].env_id)
    )
    ax.set_title(f"SAC on {stage.env_id}: ours vs {against} (band: min-max of seeds)")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(out: Path, stages: list[Stage]) -> str:
    runs = load_runs(out)
    hardware = sorted({r.get("hardware", "?") for r in runs})
    lines = [
        "# SAC learning parity: ours vs Stable-Baselines3",
        "",
        "Written by `benchmarks/sac_learning_parity.py` (the module docstring has the settings).",
        f"Machine(s): {'; '.join(hardware)}. Python {platform.python_version()}.",
        "",
    ]
    for stage in stages:
        group = [r for r in runs if r["stage"] == stage.name]
        if not group:
            continue
        lines += [f"## {stage.name}: {stage.env_id}", ""]
        baseline = []
        if stage.baseline is not None:
            other, variant = stage.baseline
            baseline = [r for r in runs if r["stage"] == other and r["variant"] == variant]
        lines += checkpoint_table(stage, group, baseline)
        lines += ["", "| run | evals | last test return | best | wall s | resumes | done |"]
        lines += ["|---|---|---|---|---|---|---|"]
        for r in sorted(group, key=lambda r: (r["variant"], r["seed"])):
            vals = [e[1] for e in r["evals"]] or [math.nan]
            lines.append(
                f"| {r['variant']} s{r['seed']} | {len(r['evals'])} | {vals[-1]:.1f} "
                f"| {max(vals):.1f} | {r['wall_s']:.0f} | {r['resumes']} | {r['done']} |"
            )
        lines.append("")
        plot(stage, group, out / f"{stage.name}.png", baseline)
        lines += [f"![{stage.name}]({stage.name}.png)", ""]
    text = "\n".join(lines)
    (out / "summary.md").write_text(text)
    return text


# -- main ----------------------------------------------------------------------------------


def plan(args: argparse.Namespace) -> tuple[list[Stage], list[RunSpec]]:
    from student_worker.hardware import bf16_is_native

    stages = [STAGES[name] for name in args.stages.split(",")]
    if args.smoke:
        stages = [smoke(s) for s in stages]
    specs = []
    for stage in stages:
        variants = [
            v
            for v in stage.variants
            if "bf16" not in v or bf16_is_native(args.device) or args.force_bf16
        ]
        if args.no_sb3:
            variants = [v for v in variants if not is_sb3(v)]
        # Seed-major order: a partial benchmark has every variant at the same seeds.
        for seed in stage.seeds:
            for v in variants:
                specs.append(RunSpec(stage, v, seed, str(args.out), str(args.state), args.device))
    if args.runs:
        patterns = args.runs.split(",")
        specs = [s for s in specs if any(fnmatch.fnmatchcase(s.key, p) for p in patterns)]
    return stages, specs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--stages", default="pendulum,walker,stumps")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument(
        "--runs",
        default="",
        help="only the runs matching these comma-separated patterns, "
        "e.g. 'walker.*.s1,stumps.*' (run keys: <stage>.<variant>.s<seed>)",
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/parity"))
    parser.add_argument("--state", type=Path, default=Path("runs/sac_parity_state"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--report", action="store_true", help="only rewrite summary.md / PNGs")
    parser.add_argument("--smoke", action="store_true", help="tiny budgets: check the machinery")
    parser.add_argument("--no-sb3", action="store_true", help="skip the reference runs")
    parser.add_argument(
        "--force-bf16", action="store_true", help="run bf16 variants even where not native"
    )
    args = parser.parse_args(argv)
    from student_worker.hardware import describe

    stages, specs = plan(args)
    print(f"hardware: {describe(args.device)}", flush=True)
    if not args.report:
        args.out.mkdir(parents=True, exist_ok=True)
        if args.jobs <= 1:
            for spec in specs:
                run(spec)
        else:
            with mp.get_context("spawn").Pool(args.jobs, maxtasksperchild=1) as pool:
                for _ in pool.imap_unordered(run, specs, chunksize=1):
                    pass
    print(report(args.out, stages))
    return 0


if __name__ == "__main__":
    sys.exit(main())
