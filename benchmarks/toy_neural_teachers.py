"""GoalGAN and Setter-Solver on the toy student, beside Random and ALP-GMM.

A sanity check of TeachMyAgent's two neural teachers (issue 23), not a study: for each
seed, each teacher trains a fresh grid student of ``student_worker.toy`` for E episodes
(the toy protocol of ``benchmarks/toy_teachers.py``); prints % of mastered cells (mean ±
std over seeds) at E/2 and E and the seconds each teacher took.

GoalGAN and Setter-Solver need a binary success; on the toy it is the mastery the score
counts (return = competence / 100 above 0.75, as the Oracle's threshold there), passed as
``success_threshold``. Everything else is the benchmark's default (``teacher_hyperparameters``).

    python benchmarks/toy_neural_teachers.py [--seeds 3] [--episodes 20000] [--noise 0.0]
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from student_worker.toy import ToyStudent, ToyStudentConfig
from teacher_service.teachers import make_teacher
from teacher_service.threads import limit_threads

LOW, HIGH = [0.0, 0.0], [3.0, 6.0]
REWARD_RANGE = (0.0, 1.0)
TEACHERS: dict[str, dict[str, Any]] = {
    "random": {},
    "alp-gmm": {},
    "goal-gan": {"success_threshold": 0.75},
    "setter-solver": {"success_threshold": 0.75},
}


def run(name: str, seed: int, episodes: int, noise: float) -> tuple[float, float, float]:
    """(% mastered at E/2, at E, seconds)."""
    teacher_seed, student_seed = (
        int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(2)
    )
    student = ToyStudent(LOW, HIGH, student_seed, ToyStudentConfig(reward_noise=noise))
    teacher = make_teacher(name, LOW, HIGH, teacher_seed, REWARD_RANGE, **TEACHERS[name])
    start = time.process_time()
    half = 0.0
    for episode in range(episodes):
        if episode == episodes // 2:
            half = student.score()
        task = teacher.sample_task()
        teacher.update(task, student.episode(task))
    return half, student.score(), time.process_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--noise", type=float, default=0.0, help="toy reward noise (std)")
    parser.add_argument("--teachers", nargs="*", default=list(TEACHERS))
    args = parser.parse_args()
    limit_threads(1)
    print(f"E = {args.episodes} episodes, {args.seeds} seeds, reward noise {args.noise}")
    print("| teacher | % mastered at E/2 | % mastered at E | CPU s per run |")
    print("|---|---|---|---|")
    for name in args.teachers:
        results = np.array([run(name, s, args.episodes, args.noise) for s in range(args.seeds)])
        half, final, seconds = results.T
        print(
            f"| {name} | {half.mean():.1f} ± {half.std():.1f} | {final.mean():.1f} ± "
            f"{final.std():.1f} | {seconds.mean():.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
