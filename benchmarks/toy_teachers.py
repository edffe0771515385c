"""The paper's protocol at toy scale, and the teachers' per-call costs.

For each seed, on the grid student of ``student_worker.toy`` (AGAIN Sec. 4 protocol with
episodes instead of env steps):

- ALP-GMM (rho = 10%) and Random run for E episodes;
- the first E/2 episodes of the ALP-GMM run are the first run: its prior feeds IN-P/T/R
  and AGAIN-P/T/R, which run E/2 more episodes on a fresh student ("from scratch") or on
  the first run's student ("fine-tune"), so every condition spends E episodes in total;
- Oracle runs for E.

Prints % of mastered cells (mean ± std over seeds) at E/2 and E, Welch's t-test against
ALP-GMM at E (``*`` better, ``-`` worse, p < 0.05), then the per-call costs of the
teachers (``update`` at 1k and 100k episodes of history, ``sample_task``, one refit).

    python benchmarks/toy_teachers.py [--seeds 30] [--episodes 20000] [--workers 2]

``--compare-backends`` runs the protocol twice on the same seeds, once per GMM refit
backend (numpy, sklearn), and prints both tables and, per condition, the paired
difference numpy - sklearn (mean ± standard error over seeds), the paired t-test and
Welch's t-test between the backends, then a sign test over the conditions' mean
differences and over every non-zero per-seed difference (two-sided binomial tests;
ties are left out). The same algorithm must give the same distribution of results
whichever backend fits the GMMs (docs/gmm-backends.md).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.statistics import sem, welch_mark, welch_p
from student_worker.toy import ToyStudent, ToyStudentConfig
from teacher_service.teachers import ALPGMMTeacher, make_teacher
from teacher_service.threads import limit_threads

LOW, HIGH = [0.0, 0.0], [3.0, 6.0]  # the Stump Tracks box; the toy maps any box onto its grid
REWARD_RANGE = (0.0, 1.0)  # toy returns are competences / 100
SECOND_RUNS = ("in-p", "in-t", "in-r", "again-p", "again-t", "again-r")
CONDITIONS = (
    *(f"{name}{suffix}" for name in reversed(SECOND_RUNS) for suffix in ("", " (fine-tune)")),
    "alp-gmm",
    "oracle",
    "random",
)


@dataclass(frozen=True)
class Protocol:
    episodes: int
    grid_transform: str
    reward_noise: float
    gmm_backend: str = "numpy"
    """The ALP-GMM refit backend of every GMM-fitting teacher (alp-gmm, again-*)."""


def run_episodes(teacher: Any, student: ToyStudent, episodes: int) -> None:
    for _ in range(episodes):
        task = teacher.sample_task()
        teacher.update(task, student.episode(task))


def run_seed(args: tuple[int, np.random.SeedSequence, Protocol]) -> dict[str, tuple[float, float]]:
    """Scores (at E/2, at E) of every condition for one seed; NaN where not applicable."""
    limit_threads(1)
    index, seed_seq, protocol = args
    half = protocol.episodes // 2
    student_seed, *teacher_seeds = (
        int(s.generate_state(1)[0]) for s in seed_seq.spawn(2 + len(CONDITIONS))
    )
    seeds = dict(zip(CONDITIONS, teacher_seeds, strict=False))
    config = ToyStudentConfig(
        grid_transform=protocol.grid_transform, reward_noise=protocol.reward_noise
    )

    def student() -> ToyStudent:
        # Same seed: the same kind of student (same grid layout), with no competence.
        return ToyStudent(LOW, HIGH, student_seed, config)

    scores: dict[str, tuple[float, float]] = {}

    first_student = student()
    backend = {"gmm_backend": protocol.gmm_backend}
    alp_gmm = make_teacher("alp-gmm", LOW, HIGH, seeds["alp-gmm"], REWARD_RANGE, rho=0.1, **backend)
    run_episodes(alp_gmm, first_student, half)
    prior = alp_gmm.export_prior()
    at_half = first_student.score()
    first_run_competence = first_student.state_dict()
    run_episodes(alp_gmm, first_student, protocol.episodes - half)
    scores["alp-gmm"] = (at_half, first_student.score())

    for name in SECOND_RUNS:
        for fine_tune in (False, True):
            condition = f"{name} (fine-tune)" if fine_tune else name
            second_student = student()
            if fine_tune:
                second_student.load_state_dict(first_run_competence)
            fits = backend if name.startswith("again") else {}  # IN fits no GMM
            teacher = make_teacher(
                name, LOW, HIGH, seeds[condition], REWARD_RANGE, prior=prior, **fits
            )
            run_episodes(teacher, second_student, protocol.episodes - half)
            scores[condition] = (float("nan"), second_student.score())

    for name in ("random", "oracle"):
        baseline_student = student()
        extra: dict[str, Any] = {}
        if name == "oracle":
            easy, hard = baseline_student.oracle_corners()
            extra = {"easy_corner": easy, "hard_corner": hard, "reward_threshold": 0.75}
        teacher = make_teacher(name, LOW, HIGH, seeds[name], REWARD_RANGE, **extra)
        run_episodes(teacher, baseline_student, half)
        at_half = baseline_student.score()
        run_episodes(teacher, baseline_student, protocol.episodes - half)
        scores[name] = (at_half, baseline_student.score())
    print(f"  seed {index} done", file=sys.stderr, flush=True)
    return scores


def format_table(results: list[dict[str, tuple[float, float]]], episodes: int) -> str:
    def cell(values: np.ndarray, mark: str = "") -> str:
        if np.all(np.isnan(values)):
            return "—"
        return f"{np.mean(values):.1f} ± {np.std(values):.1f}{mark}"

    reference = np.array([r["alp-gmm"][1] for r in results])
    lines = [
        f"| condition | % mastered at E/2 = {episodes // 2} | % mastered at E = {episodes} |",
        "|---|---|---|",
    ]
    for condition in CONDITIONS:
        half = np.array([r[condition][0] for r in results])
        full = np.array([r[condition][1] for r in results])
        mark = "" if condition == "alp-gmm" else welch_mark(full, reference)
        lines.append(f"| {condition} | {cell(half)} | {cell(full, mark)} |")
    return "\n".join(lines)


Scores = list[dict[str, tuple[float, float]]]


def _sign_test(differences: np.ndarray) -> tuple[int, int, float]:
    """Positive and negative counts of ``differences`` (zeros left out) and the two-sided
    binomial p-value of that split under p = 1/2 (1.0 when there is no non-zero one)."""
    from scipy import stats

    positive, negative = int(np.sum(differences > 0)), int(np.sum(differences < 0))
    if positive + negative == 0:
        return 0, 0, 1.0
    return positive, negative, float(stats.binomtest(positive, positive + negative).pvalue)


def _paired_p(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sided paired t-test p-value; NaN when every difference is the same."""
    from scipy import stats

    differences = a - b
    if differences.size < 2 or np.all(differences == differences[0]):
        return math.nan
    return float(stats.ttest_rel(a, b).pvalue)


def format_backend_comparison(numpy_results: Scores, sklearn_results: Scores) -> str:
    """Per condition at E: both backends, the paired difference and its tests; the sign
    tests and the mean absolute difference below."""

    def cell(values: np.ndarray) -> str:
        return f"{np.mean(values):.1f} ± {np.std(values):.1f}"

    def p_text(p: float) -> str:
        return "—" if math.isnan(p) else f"{p:.2f}"

    lines = [
        "| condition | numpy at E | sklearn at E | numpy − sklearn (mean ± SE) "
        "| seeds +/−/0 | paired t p | Welch p |",
        "|---|---|---|---|---|---|---|",
    ]
    mean_differences, all_differences, two_stage = [], [], []
    for condition in CONDITIONS:
        a = np.array([r[condition][1] for r in numpy_results])
        b = np.array([r[condition][1] for r in sklearn_results])
        differences = a - b
        positive, negative, _ = _sign_test(differences)
        ties = differences.size - positive - negative
        mean_differences.append(float(differences.mean()))
        all_differences.extend(differences.tolist())
        if condition.split(" ")[0] in SECOND_RUNS:
            two_stage.append(float(differences.mean()))
        lines.append(
            f"| {condition} | {cell(a)} | {cell(b)} | {differences.mean():+.2f} ± "
            f"{sem(differences):.2f} | {positive}/{negative}/{ties} "
            f"| {p_text(_paired_p(a, b))} | {p_text(welch_p(a, b))} |"
        )
    n_plus, n_minus, p_conditions = _sign_test(np.array(mean_differences))
    s_plus, s_minus, p_seeds = _sign_test(np.array(all_differences))
    t_plus, t_minus, p_two_stage = _sign_test(np.array(two_stage))
    lines += [
        "",
        f"sign test over the {len(CONDITIONS)} conditions' mean differences: "
        f"{n_plus} +, {n_minus} −, p = {p_conditions:.2f}; over the twelve two-stage "
        f"conditions: {t_plus} +, {t_minus} −, p = {p_two_stage:.2f}",
        f"sign test over every non-zero per-seed difference: {s_plus} +, {s_minus} −, "
        f"p = {p_seeds:.2f}",
        f"mean absolute difference of the condition means: "
        f"{np.mean(np.abs(mean_differences)):.2f} points (largest "
        f"{np.max(np.abs(mean_differences)):.2f}); mean absolute per-seed difference: "
        f"{np.mean(np.abs(all_differences)):.2f} points",
    ]
    return "\n".join(lines)


def _commit() -> str:
    """The checked-out commit (and whether the tree differs from it), for the record."""
    try:
        root = Path(__file__).resolve().parent.parent
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return f"{head or 'unknown'}{' (with uncommitted changes)' if dirty else ''}"


def run_protocol(protocol: Protocol, seeds: int, root_seed: int, workers: int) -> Scores:
    jobs = [(i, s, protocol) for i, s in enumerate(np.random.SeedSequence(root_seed).spawn(seeds))]
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return pool.map(run_seed, jobs, chunksize=1)
    return [run_seed(job) for job in jobs]


def timed_calls(call: Any, count: int) -> np.ndarray:
    durations = np.empty(count)
    for i in range(count):
        start = time.perf_counter()
        call()
        durations[i] = time.perf_counter() - start
    return durations


def measure_costs(seed: int) -> dict[str, float]:
    """Median/p99 costs in microseconds (refit in milliseconds)."""
    rng = np.random.default_rng(seed)
    student = ToyStudent(LOW, HIGH, seed)
    costs: dict[str, float] = {}

    def fill(teacher: Any, episodes: int) -> None:
        run_episodes(teacher, student, episodes)

    def update_cost(teacher: Any, label: str) -> None:
        tasks = [teacher.space.uniform(rng) for _ in range(2000)]
        rewards = rng.random(2000)
        calls = iter(zip(tasks, rewards, strict=True))

        def one() -> None:
            task, reward = next(calls)
            teacher.update(task, float(reward))

        durations = timed_calls(one, 2000) * 1e6
        costs[f"update median @{label}"] = float(np.median(durations))
        costs[f"update p99 @{label}"] = float(np.percentile(durations, 99))

    # 1k history, real refits every 250 episodes: report the calls without a refit.
    small = make_teacher("alp-gmm", LOW, HIGH, seed, REWARD_RANGE, fit_rate=10**9)
    fill(small, 1000)
    update_cost(small, "1k")
    # 100k history: fit_rate out of reach so the fill takes seconds, not minutes.
    large = make_teacher("alp-gmm", LOW, HIGH, seed, REWARD_RANGE, fit_rate=10**9)
    fill(large, 100_000)
    update_cost(large, "100k")

    fitted = make_teacher("alp-gmm", LOW, HIGH, seed, REWARD_RANGE)
    fill(fitted, 1000)
    durations = timed_calls(fitted.sample_task, 5000) * 1e6
    costs["sample_task median"] = float(np.median(durations))
    costs["sample_task p99"] = float(np.percentile(durations, 99))
    assert isinstance(fitted, ALPGMMTeacher)
    costs["refit median (ms)"] = float(np.median(timed_calls(fitted._fit, 10)) * 1e3)
    return costs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=30, help="seeds per condition (30)")
    parser.add_argument("--episodes", type=int, default=20_000, help="total budget E (20000)")
    parser.add_argument("--workers", type=int, default=2, help="processes (one per CPU)")
    parser.add_argument("--seed", type=int, default=0, help="root seed of the whole study")
    parser.add_argument("--grid-transform", default="flip", choices=("none", "flip", "shuffle"))
    parser.add_argument("--reward-noise", type=float, default=0.0)
    parser.add_argument(
        "--gmm-backend",
        default="numpy",
        choices=("numpy", "sklearn"),
        help="ALP-GMM refit backend (numpy: the default batched EM; sklearn: the reference's)",
    )
    parser.add_argument(
        "--compare-backends",
        action="store_true",
        help="run the protocol with both GMM backends on the same seeds and compare them",
    )
    parser.add_argument("--skip-costs", action="store_true", help="only the protocol table")
    parser.add_argument("--json", type=Path, help="also write the raw scores here")
    args = parser.parse_args(argv)
    limit_threads(1)

    backends = ("numpy", "sklearn") if args.compare_backends else (args.gmm_backend,)
    print(
        f"toy protocol: {args.seeds} seeds x {len(CONDITIONS)} conditions, E = {args.episodes} "
        f"episodes, grid transform {args.grid_transform!r}, root seed {args.seed}, "
        f"GMM backend {' and '.join(backends)}, {args.workers} workers, commit {_commit()}",
        file=sys.stderr,
    )
    runs: dict[str, Scores] = {}
    for backend in backends:
        protocol = Protocol(args.episodes, args.grid_transform, args.reward_noise, backend)
        start = time.perf_counter()
        runs[backend] = run_protocol(protocol, args.seeds, args.seed, args.workers)
        elapsed = time.perf_counter() - start
        if args.compare_backends:
            print(f"\nGMM backend {backend}:\n")
        print(format_table(runs[backend], args.episodes))
        print(f"\n({elapsed:.0f} s wall clock)")
    if args.compare_backends:
        print("\nBackends compared on the same seeds, % mastered at E:\n")
        print(format_backend_comparison(runs["numpy"], runs["sklearn"]))
    if args.json:
        raw: Any = runs if args.compare_backends else runs[backends[0]]
        args.json.write_text(json.dumps(raw, indent=1))

    if not args.skip_costs:
        costs = measure_costs(args.seed)
        print("\n| teacher call | cost |\n|---|---|")
        for label, value in costs.items():
            unit = "ms" if "(ms)" in label else "µs"
            print(f"| {label.replace(' (ms)', '')} | {value:.1f} {unit} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
