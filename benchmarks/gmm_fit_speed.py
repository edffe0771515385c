"""Speed and quality of the ALP-GMM refit's two backends on the same windows.

A refit (AGAIN appendix A, Alg. 1; ALP-GMM 2019) fits k = 2..10 full-covariance GMMs on
the last 250 ``[task..., alp]`` vectors and keeps the lowest AIC. This times
:class:`GMMFitJob` with ``backend="numpy"`` (batched over every k) and ``"sklearn"``
(one ``GaussianMixture`` per k) on the same windows, in the same process, one BLAS
thread, interleaved call by call so that a neighbour's load hits both alike. The ratio
of the medians is the figure; absolute milliseconds depend on the machine.

Windows: the refit windows of a real ALP-GMM run on the toy student (2-D tasks, so
250 x 3), and synthetic 250 x 6 windows (5-D tasks, exponential ALPs). Quality, per
window and seed: the kept model's mean log-likelihood per sample under each backend
(the gap is sklearn minus numpy: positive when sklearn's fit is more likely) and
whether both keep the same k. The numpy backend draws scikit-learn's random stream, so
from the same seed both should keep the same k with the same likelihood (round-off aside)
on nearly every window (docs/gmm-backends.md).

    python benchmarks/gmm_fit_speed.py [--windows 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np

from student_worker.toy import ToyStudent
from teacher_service.teachers import ALPGMMTeacher, make_teacher
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.gmm_fit import GMM_BACKENDS, GMMFitJob
from teacher_service.threads import limit_threads

LOW, HIGH = [0.0, 0.0], [3.0, 6.0]
FIT_RATE = 250


def toy_run_windows(count: int, seed: int) -> list[np.ndarray]:
    """The refit windows of an ALP-GMM run on the toy student (one per ``FIT_RATE``)."""
    teacher = make_teacher("alp-gmm", LOW, HIGH, seed, (0.0, 1.0))
    assert isinstance(teacher, ALPGMMTeacher)
    student = ToyStudent(LOW, HIGH, seed)
    windows = []
    while len(windows) < count:
        for _ in range(FIT_RATE):
            task = teacher.sample_task()
            teacher.update(task, student.episode(task))
        windows.append(
            np.column_stack([teacher.history.tasks[-FIT_RATE:], teacher.history.alps[-FIT_RATE:]])
        )
    return windows


def synthetic_windows(count: int, task_dim: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [
        np.column_stack(
            [rng.uniform(0.0, 1.0, (FIT_RATE, task_dim)), rng.exponential(0.1, FIT_RATE)]
        )
        for _ in range(count)
    ]


def mean_log_likelihood(mixture: ALPMixture, window: np.ndarray) -> float:
    """Mean per-sample log-likelihood of ``window`` under ``mixture`` (log-sum-exp)."""
    d = window.shape[1]
    cholesky = np.linalg.cholesky(mixture.covariances)  # (k, d, d)
    gap = window[None, :, :] - mixture.means[:, None, :]  # (k, n, d)
    whitened = np.linalg.solve(cholesky[:, None], gap[..., None])[..., 0]
    log_det = 2.0 * np.log(np.diagonal(cholesky, axis1=1, axis2=2)).sum(axis=1)
    log_density = -0.5 * ((whitened**2).sum(axis=2) + log_det[:, None] + d * np.log(2 * np.pi))
    weighted = log_density + np.log(mixture.weights)[:, None]
    peak = weighted.max(axis=0)
    return float(np.mean(peak + np.log(np.exp(weighted - peak).sum(axis=0))))


@dataclass
class Row:
    label: str
    ms: dict[str, list[float]]
    gaps: list[float]
    same_k: list[bool]

    def line(self) -> str:
        numpy_ms, sklearn_ms = (float(np.median(self.ms[b])) for b in GMM_BACKENDS)
        ratio = sklearn_ms / numpy_ms
        return (
            f"| {self.label} | {numpy_ms:.2f} | {sklearn_ms:.2f} | **{ratio:.1f}x** "
            f"| {np.median(self.gaps):+.4f} [{np.percentile(self.gaps, 10):+.3f}, "
            f"{np.percentile(self.gaps, 90):+.3f}] | {np.mean(self.same_k):.0%} |"
        )


def measure(label: str, windows: list[np.ndarray], repeats: int) -> Row:
    row = Row(label, {b: [] for b in GMM_BACKENDS}, [], [])
    for index, window in enumerate(windows):
        jobs = {b: GMMFitJob(window, index, 2, 10, 100, backend=b) for b in GMM_BACKENDS}
        results = {}
        for repeat in range(repeats):
            # Alternate which backend goes first, so neither always runs on a warm cache.
            order = GMM_BACKENDS if repeat % 2 == 0 else GMM_BACKENDS[::-1]
            for backend in order:
                start = time.perf_counter()
                results[backend] = jobs[backend].run()
                row.ms[backend].append((time.perf_counter() - start) * 1e3)
        row.gaps.append(
            mean_log_likelihood(results["sklearn"], window)
            - mean_log_likelihood(results["numpy"], window)
        )
        row.same_k.append(results["sklearn"].size == results["numpy"].size)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--windows", type=int, default=20, help="windows per kind (20)")
    parser.add_argument("--repeats", type=int, default=5, help="timed fits per window (5)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    limit_threads(1, include_torch=False)

    rows = [
        measure("toy ALP-GMM run, 250 x 3", toy_run_windows(args.windows, args.seed), args.repeats),
        measure("5-D tasks, 250 x 6", synthetic_windows(args.windows, 5, args.seed), args.repeats),
    ]
    print(
        f"GMM refit, k = 2..10, {args.windows} windows x {args.repeats} repeats per kind, "
        "1 BLAS thread\n"
    )
    print(
        "| windows | numpy median ms | sklearn median ms | speed-up | "
        "log-lik gap median [p10, p90] | same k |"
    )
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(row.line())
    return 0


if __name__ == "__main__":
    sys.exit(main())
