"""Shared fixtures for the teacher tests: a real first run on the toy student."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from student_worker.toy import ToyStudent
from teacher_service.teachers import CurriculumState, Prior, Teacher, make_teacher

LOW, HIGH = [0.0, 0.0], [3.0, 6.0]
TOY_REWARDS = (0.0, 1.0)


def handmade_prior(
    thresholds: list[float], reward_range: tuple[float, float] = TOY_REWARDS
) -> Prior:
    """A prior whose C is one Gaussian (ALP 0.5, near (1, 3)) per entry of ``thresholds``
    (its R), so that tests control IN-R's thresholds exactly."""
    from teacher_service.teachers.gaussians import ALPMixture
    from teacher_service.teachers.prior import PriorGMM
    from teacher_service.teachers.task_space import RewardRange, TaskSpace

    gmms = tuple(
        PriorGMM(
            250 * (t + 1),
            ALPMixture(
                np.array([1.0]),
                np.array([[1.0 + 0.1 * t, 3.0, 0.5]]),
                np.array([np.diag([0.04, 0.09, 0.01])]),
            ),
            threshold,
        )
        for t, threshold in enumerate(thresholds)
    )
    space = TaskSpace.from_bounds(LOW, HIGH)
    return Prior(space, RewardRange.from_pair(reward_range), gmms, 250 * len(gmms))


def same_state(a: CurriculumState, b: CurriculumState) -> bool:
    """Curriculum states equal, NaN (an empty window's mean) equal to NaN."""
    extras = (sorted(a.extra.items()), sorted(b.extra.items()))
    keys = [[k for k, _ in e] for e in extras]
    values = [np.array([v for _, v in e], dtype=np.float64) for e in extras]
    return (
        replace(a, extra={}) == replace(b, extra={})
        and keys[0] == keys[1]
        and np.array_equal(values[0], values[1], equal_nan=True)
    )


def drive(teacher: Teacher, student: ToyStudent, episodes: int) -> list[np.ndarray]:
    """Run ``episodes`` sample/update rounds; return the tasks that were proposed."""
    tasks = []
    for _ in range(episodes):
        task = teacher.sample_task()
        teacher.update(task, student.episode(task))
        tasks.append(task)
    return tasks


@pytest.fixture(scope="session")
def first_run() -> tuple[Teacher, dict[str, Any]]:
    """An ALP-GMM first run of 3000 episodes on the toy student, and its prior."""
    teacher = make_teacher("alp-gmm", LOW, HIGH, seed=11, reward_range=TOY_REWARDS)
    drive(teacher, ToyStudent(LOW, HIGH, seed=3), 3000)
    return teacher, teacher.export_prior()


@pytest.fixture(scope="session")
def prior(first_run: tuple[Teacher, dict[str, Any]]) -> dict[str, Any]:
    return first_run[1]
