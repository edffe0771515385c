"""Shared checks of the TeachMyAgent teachers (ADR, Covar-GMM, RIAC): an exact state
round trip mid-run, and a real service that restarts and carries on with the same tasks."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from student_worker.toy import ToyStudent, ToyStudentConfig
from teacher_service.teachers import Teacher, decode_state, encode_state, make_teacher
from teacher_service.testing import running_service
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS


def toy(seed: int = 3) -> ToyStudent:
    return ToyStudent(LOW, HIGH, seed, ToyStudentConfig(grid_transform="none"))


def drive(teacher: Teacher, student: ToyStudent, episodes: int) -> np.ndarray:
    tasks = []
    for _ in range(episodes):
        task = teacher.sample_task()
        teacher.update(task, student.episode(task))
        tasks.append(task)
    return np.array(tasks)


def check_state_round_trip(name: str, hyperparameters: dict[str, Any], split: int, rest: int):
    """Save after ``split`` episodes, restore into a fresh teacher (through the bytes the
    store writes), and check that both continue with the same tasks for ``rest`` more."""
    original = make_teacher(name, LOW, HIGH, 11, TOY_REWARDS, **hyperparameters)
    student = toy()
    drive(original, student, split)
    saved = original.state_dict()
    restored = make_teacher(name, LOW, HIGH, 11, TOY_REWARDS, **hyperparameters)
    restored.load_state_dict(decode_state(encode_state(saved)))
    twin = toy()
    twin.load_state_dict(student.state_dict())
    np.testing.assert_array_equal(drive(original, student, rest), drive(restored, twin, rest))
    assert original.curriculum_state() == restored.curriculum_state()
    assert encode_state(original.state_dict()) == encode_state(restored.state_dict())
    return original


def check_service_restart(
    tmp_path: Path, name: str, hyperparameters: dict[str, Any], before: int, after: int
) -> None:
    """AddStudent, ``before`` toy reports, a server restart on the same database, and
    ``after`` more: every task the service issues is the local teacher's."""
    db = str(tmp_path / "service.db")
    local = make_teacher(name, LOW, HIGH, 5, TOY_REWARDS, **hyperparameters)
    served_student, local_student = toy(), toy()

    def episodes(client: Any, count: int) -> None:
        for _ in range(count):
            issued = client.sample_task("room", "s")
            expected = local.sample_task()
            np.testing.assert_array_equal(issued.values, expected)
            reward = served_student.episode(issued.values)
            local.update(expected, local_student.episode(expected))
            client.report_episode("room", "s", issued.task_id, reward)

    with running_service(db=db) as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=TOY_REWARDS)
        info = client.add_student("room", "s", name, seed=5, hyperparameters=hyperparameters)
        assert info.teacher.algorithm == name
        episodes(client, before)
    with running_service(db=db) as (_, client):
        assert client.get_student("room", "s").episodes == before
        episodes(client, after)
        assert client.get_student("room", "s").episodes == before + after
        view = client.curriculum("room", "s")
        assert view.state.algorithm == name
        assert view.state.episodes == before + after
