"""Classroom teaching through a real service: toy elders of two kinds, and new students.

The toy's kinds are its rotations (the Meta-ACL classroom toy's hidden "morphology"): a
kind-0 student learns from the corner (0, 0) of the unit box, a kind-2 one from (1, 1).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from student_worker.toy import ToyStudent, ToyStudentConfig
from teacher_service.models import AssessmentPlan
from teacher_service.teachers import Elder, make_teacher

LOW, HIGH, REWARDS = [0.0, 0.0], [1.0, 1.0], (0.0, 1.0)
CELLS = 4
PRETRAIN, ELDER_EPISODES = 100, 400
FAST = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}
NEW_STUDENT = {**FAST, "pretest_grid": CELLS, "pretrain_episodes": PRETRAIN, "k": 2}


def toy(rotation: int, seed: int = 3) -> ToyStudent:
    return ToyStudent(LOW, HIGH, seed, ToyStudentConfig(cells_per_dim=CELLS, rotation=rotation))


def drive(client: Any, room: str, student_id: str, learner: ToyStudent, episodes: int) -> list:
    """``episodes`` episodes of ``learner`` through the service; the tasks issued."""
    tasks = []
    with client.episodes(room, student_id) as stream:
        task = stream.first()
        for _ in range(episodes):
            tasks.append(task.values.tolist())
            task = stream.report(task.task_id, learner.episode(task.values))
    return tasks


def follow(twin: Any, twin_learner: ToyStudent, tasks: list) -> None:
    """Check that the service issued ``tasks`` (one :func:`drive`) as the library teacher
    ``twin`` proposes them, training ``twin_learner`` alike. :func:`drive` leaves its last
    task issued and never run (its stream ends there): the twin draws it too."""
    for task in tasks:
        expected = twin.sample_task()
        np.testing.assert_array_equal(task, expected)
        twin.update(expected, twin_learner.episode(expected))
    twin.sample_task()


def elder_plan(kind: int) -> AssessmentPlan:
    return AssessmentPlan(CELLS, PRETRAIN, join_pool=True, kind=f"r{kind}")


def train_elder(client: Any, room: str, student_id: str, kind: int, seed: int) -> Any:
    """An ALP-GMM student of ``kind`` that takes both assessments (and so joins the pool);
    the acknowledgement of its final assessment."""
    client.add_student(
        room, student_id, "alp-gmm", seed=seed, hyperparameters=FAST, assessments=elder_plan(kind)
    )
    learner = toy(kind, seed)
    plan = client.assessment_plan(room, student_id)
    drive(client, room, student_id, learner, PRETRAIN)
    client.report_assessment(room, student_id, "pretest", PRETRAIN, learner.profile(plan.tasks))
    drive(client, room, student_id, learner, ELDER_EPISODES - PRETRAIN)
    return client.report_assessment(
        room, student_id, "final", ELDER_EPISODES, learner.profile(plan.tasks)
    )


def build_pool(client: Any, room: str) -> list[str]:
    """Two elders per kind 0 and 2; their names, in the order they joined."""
    names = []
    for kind in (0, 2):
        for index in range(2):
            name = f"elder-r{kind}-{index}"
            ack = train_elder(client, room, name, kind, seed=10 * kind + index)
            assert ack.joined_pool, ack.pool_refusal
            names.append(name)
    return names


def elders_of(client: Any, room: str, names: list[str]) -> list[Elder]:
    """The pool as library elders (to replay the service's choice in-process)."""
    members = {m.student_id: m for m in client.pool(room)}
    return [
        Elder(
            name,
            client.export_prior(room, name),
            np.array(members[name].elder["pretest"]),
            PRETRAIN,
            np.array(members[name].elder["final"]),
        )
        for name in names
    ]


def local_twin(elders: list[Elder], seed: int) -> Any:
    """The library teacher a classroom-again student of the service must equal."""
    return make_teacher(
        "classroom-again", LOW, HIGH, seed, REWARDS, classroom=elders, **NEW_STUDENT
    )
