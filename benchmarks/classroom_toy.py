"""Meta-ACL's toy classroom in-process: does a classroom of elders help a new student?

The reference experiment (flowersteam/meta-acl readme, "Launching AGAIN"; ``toy_run.py``
with ``teachDRL/toy_env/classroom_toy_env.py``): students of four hidden kinds, the same
grid turned by 0, 1, 2 or 3 quarter turns (here ``ToyStudentConfig(rotation=k)``), so
each kind starts learning in another corner of the task box.

1. The classroom: ``--elders`` students per kind trained under ALP-GMM (rho = 10%) for E
   episodes; each leaves its prior, its pre-test profile at P = E/10 episodes (its
   competences on the cells, read through the teacher's pre-test grid) and its final
   profile.
2. New students, one per seed, of a random kind, for E episodes under:
   - ``classroom-again``: the whole classroom, all four kinds;
   - ``control (other kinds)``: classroom-again with only the elders of the three other
     kinds, so no elder matches the new student's kind;
   - ``alp-gmm`` and ``random``.
   Classroom-again pre-trains as an ALP-GMM with the same seed, so up to P every ALP-GMM
   condition of a seed runs the same episodes, and differences come from the pre-test on.

Prints % of mastered cells (mean ± std over seeds) at P and E, Welch's t-test against
ALP-GMM at E (``*`` better, ``-`` worse, p < 0.05, and the p-value), and how often the
chosen elder was of the new student's kind.

    python benchmarks/classroom_toy.py [--seeds 16] [--elders 5] [--episodes 20000]
        [--workers 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from typing import Any

import numpy as np

from orchestration.statistics import welch_mark, welch_p
from student_worker.hardware import describe
from student_worker.toy import ToyStudent, ToyStudentConfig
from teacher_service.teachers import Elder, make_teacher
from teacher_service.teachers.classroom import pretest_tasks
from teacher_service.teachers.task_space import TaskSpace
from teacher_service.threads import limit_threads

LOW, HIGH = [0.0, 0.0], [1.0, 1.0]  # the reference's toy box
REWARD_RANGE = (0.0, 1.0)  # toy returns are competences / 100
KINDS = 4
CONDITIONS = ("classroom-again", "control (other kinds)", "alp-gmm", "random")


def profile(student: ToyStudent, tasks: np.ndarray) -> list[float]:
    """Returns on the pre-test set without practice (:meth:`ToyStudent.profile`)."""
    return student.profile(tasks)


def train(
    teacher: Any, student: ToyStudent, episodes: int, pretest_at: int, tasks: np.ndarray
) -> tuple[list[float], float]:
    """Run ``episodes``; return the pre-test profile at ``pretest_at`` and the score there.
    A classroom teacher gets its pre-test then (as ``toy_run.py`` calls send_test_info)."""
    pre: list[float] = []
    at_pretest = 0.0
    for episode in range(episodes):
        if episode == pretest_at:
            pre, at_pretest = profile(student, tasks), student.score()
            if teacher.takes_pretest:
                teacher.receive_pretest(pre)
        task = teacher.sample_task()
        teacher.update(task, student.episode(task))
    return pre, at_pretest


def train_elder(job: tuple[int, int, int, int, int]) -> dict[str, Any]:
    limit_threads(1)
    started = time.process_time()
    kind, index, seed, episodes, cells = job
    pretest_at = episodes // 10
    config = ToyStudentConfig(cells_per_dim=cells, rotation=kind)
    tasks = pretest_tasks(TaskSpace.from_bounds(LOW, HIGH), cells)
    teacher = make_teacher("alp-gmm", LOW, HIGH, seed, REWARD_RANGE, rho=0.1)
    student = ToyStudent(LOW, HIGH, seed, config)
    pre, _ = train(teacher, student, episodes, pretest_at, tasks)
    elder = Elder(
        f"kind{kind}-{index}",
        teacher.export_prior(),
        pre,
        pretest_at,
        profile(student, tasks),
    )
    print(f"  elder {elder.name}: {student.score():.0f}% mastered", file=sys.stderr, flush=True)
    cpu = time.process_time() - started
    return {"kind": kind, "elder": elder.to_dict(), "score": student.score(), "cpu_s": cpu}


def run_student(job: tuple[int, int, int, int, int, list[dict[str, Any]]]) -> dict[str, Any]:
    limit_threads(1)
    started = time.process_time()
    index, seed, kind, episodes, cells, elders = job
    pretest_at = episodes // 10
    config = ToyStudentConfig(cells_per_dim=cells, rotation=kind)
    tasks = pretest_tasks(TaskSpace.from_bounds(LOW, HIGH), cells)
    classroom_options = {"pretest_grid": cells, "pretrain_episodes": pretest_at}
    everyone = [Elder.from_dict(e["elder"]) for e in elders]
    others = [Elder.from_dict(e["elder"]) for e in elders if e["kind"] != kind]
    result: dict[str, Any] = {"seed_index": index, "kind": kind}
    for condition in CONDITIONS:
        options: dict[str, Any] = {}
        name = condition
        if condition == "classroom-again":
            options = {"classroom": everyone, **classroom_options}
        elif condition.startswith("control"):
            name, options = "classroom-again", {"classroom": others, **classroom_options}
        teacher = make_teacher(name, LOW, HIGH, seed, REWARD_RANGE, **options)
        student = ToyStudent(LOW, HIGH, seed, config)
        _, at_pretest = train(teacher, student, episodes, pretest_at, tasks)
        result[condition] = (at_pretest, student.score())
        if name == "classroom-again":
            chosen = teacher.selection.name  # type: ignore[attr-defined]
            result[f"{condition} elder"] = chosen
    print(f"  new student {index} (kind {kind}) done", file=sys.stderr, flush=True)
    result["cpu_s"] = time.process_time() - started
    return result


def _map(function: Any, jobs: list[Any], workers: int) -> list[Any]:
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            return pool.map(function, jobs, chunksize=1)
    return [function(job) for job in jobs]


def format_table(students: list[dict[str, Any]], episodes: int) -> str:
    pretest_at = episodes // 10
    reference = np.array([s["alp-gmm"][1] for s in students])
    lines = [
        f"| condition | % mastered at P = {pretest_at} | % mastered at E = {episodes} "
        "| Welch p vs ALP-GMM at E |",
        "|---|---|---|---|",
    ]
    for condition in CONDITIONS:
        at_p = np.array([s[condition][0] for s in students])
        at_e = np.array([s[condition][1] for s in students])
        mark, p = "", ""
        if condition != "alp-gmm":
            mark = welch_mark(at_e, reference)
            p = f"{welch_p(at_e, reference):.3g}"
        lines.append(
            f"| {condition} | {at_p.mean():.1f} ± {at_p.std(ddof=1):.1f} "
            f"| {at_e.mean():.1f} ± {at_e.std(ddof=1):.1f}{mark} | {p} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=16, help="new students per condition")
    parser.add_argument("--elders", type=int, default=5, help="elders per kind (5)")
    parser.add_argument("--episodes", type=int, default=20_000, help="budget E per student")
    parser.add_argument("--cells", type=int, default=10, help="cells per dimension (10)")
    parser.add_argument("--workers", type=int, default=2, help="processes (one per CPU)")
    parser.add_argument("--seed", type=int, default=0, help="root seed of the whole study")
    parser.add_argument("--json", help="also write the raw results here")
    args = parser.parse_args(argv)
    limit_threads(1)
    print(f"CPU: {describe()}")
    print(
        f"classroom toy: {KINDS} kinds x {args.elders} elders, {args.seeds} new students, "
        f"E = {args.episodes} episodes, pre-test at P = {args.episodes // 10}, "
        f"{args.cells} x {args.cells} cells, root seed {args.seed}, {args.workers} workers"
    )
    root = np.random.SeedSequence(args.seed)
    elder_root, student_root, kind_root = root.spawn(3)
    elder_seeds = [int(s.generate_state(1)[0]) for s in elder_root.spawn(KINDS * args.elders)]
    start = time.perf_counter()
    elder_jobs = [
        (kind, i, elder_seeds[kind * args.elders + i], args.episodes, args.cells)
        for kind in range(KINDS)
        for i in range(args.elders)
    ]
    elders = _map(train_elder, elder_jobs, args.workers)
    kinds = np.random.default_rng(kind_root).integers(0, KINDS, size=args.seeds)
    student_seeds = [int(s.generate_state(1)[0]) for s in student_root.spawn(args.seeds)]
    jobs = [
        (i, student_seeds[i], int(kinds[i]), args.episodes, args.cells, elders)
        for i in range(args.seeds)
    ]
    students = _map(run_student, jobs, args.workers)
    elapsed = time.perf_counter() - start

    kind_of = {e["elder"]["name"]: e["kind"] for e in elders}
    print("\nElders (ALP-GMM), % mastered at E by kind:")
    for kind in range(KINDS):
        scores = [e["score"] for e in elders if e["kind"] == kind]
        print(f"  kind {kind}: " + ", ".join(f"{s:.0f}" for s in scores))
    print(f"\nNew students' kinds: {np.bincount(kinds, minlength=KINDS).tolist()} (kinds 0..3)\n")
    print(format_table(students, args.episodes))
    matched = sum(kind_of[s["classroom-again elder"]] == s["kind"] for s in students)
    print(
        f"\nclassroom-again chose an elder of the new student's kind for {matched} of "
        f"{len(students)} students (chance: {args.elders}/{KINDS * args.elders} per pick)."
    )
    cpu = sum(e["cpu_s"] for e in elders) + sum(s["cpu_s"] for s in students)
    print(
        f"\n({elapsed:.0f} s wall clock with {args.workers} workers; {cpu:.0f} s of CPU time "
        "in all, what one unshared core would take)"
    )
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(
                {
                    "elders": [{k: e[k] for k in ("kind", "score")} for e in elders],
                    "students": students,
                },
                handle,
                indent=1,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
