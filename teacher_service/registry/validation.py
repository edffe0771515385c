"""Checks at the door: ids, task ids, rewards, seeds, classroom specs, reported tasks.

Pure functions, raising ``ValueError`` (INVALID_ARGUMENT) or :class:`NotFoundError`
with a message that names the offending value; nothing here touches state.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np

from teacher_service.errors import NotFoundError, shown
from teacher_service.models import AssessmentPlan, ClassroomSpec, TeacherSpec
from teacher_service.registry.limits import MAX_KINDS, max_pretest_tasks, plan_bytes
from teacher_service.teachers.classroom import MAX_PRETEST_TASKS
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = [
    "check_id",
    "check_reward",
    "check_same_task",
    "check_seed",
    "checked_classroom",
    "checked_kinds",
    "checked_plan",
    "shown",
    "task_id",
    "task_number",
]

# Always fullmatch: with match(), "$" also matches before a final newline ("c\n").
_ID = re.compile(r"[A-Za-z0-9._-]{1,128}")
_TASK_ID = re.compile(r"t(\d{1,18})\.(\d{1,18})")
_KIND = re.compile(r"[A-Za-z0-9._-]{0,64}")


def check_id(kind: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise ValueError(
            f"{kind} id must be 1 to 128 characters from A-Z a-z 0-9 . _ -, got {shown(value)}"
        )
    return value


def task_id(key: int, n: int) -> str:
    """The id of task ``n`` of the student with key ``key`` (keys are never reused)."""
    return f"t{key}.{n}"


def task_number(task_id: str, key: int, student_id: str, classroom_id: str) -> int:
    """The task number ``n`` of ``task_id``, which must belong to the student ``key``."""
    match = _TASK_ID.fullmatch(task_id) if isinstance(task_id, str) else None
    if match is None:
        raise ValueError(f"malformed task id {shown(task_id)} (expected e.g. 't3.17')")
    if int(match.group(1)) != key:
        raise NotFoundError(
            f"task {task_id} was not issued to student {student_id!r} of classroom {classroom_id!r}"
        )
    return int(match.group(2))


def check_reward(reward: float, task_id: str) -> float:
    if isinstance(reward, bool) or not isinstance(reward, int | float):
        raise ValueError(f"reward must be a number, got {type(reward).__name__}")
    if not math.isfinite(reward):
        raise ValueError(f"reward must be finite, got {reward} (for task {task_id})")
    # + 0.0 turns -0.0 into 0.0: SQLite stores a REAL -0.0 as 0, so without it a teacher
    # replayed from the store would differ from the live one in the sign of a zero.
    return float(reward) + 0.0


def check_seed(spec: TeacherSpec) -> None:
    if isinstance(spec.seed, bool) or not isinstance(spec.seed, int) or spec.seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {spec.seed!r}")
    if spec.seed >= 2**63:
        raise ValueError(f"seed must be below 2**63, got {spec.seed}")


def check_same_task(
    space: TaskSpace, task_id: str, issued: np.ndarray, reported: Sequence[float]
) -> None:
    """A report that repeats its task's values must repeat the issued ones."""
    if list(reported) == issued.tolist():
        return  # the very task issued (inside the box): the common case, checked cheaply
    checked = space.validate_task(reported)  # names wrong dimensions / out-of-box values
    if not np.allclose(checked, issued, rtol=1e-9, atol=1e-12):
        raise ValueError(
            f"task {task_id} was issued as {issued.tolist()}, but the report says it ran "
            f"{list(reported)}"
        )


def checked_classroom(spec: ClassroomSpec, max_dimensions: int) -> ClassroomSpec:
    """The classroom ``spec`` normalised (default names, float bounds), or ValueError."""
    check_id("classroom", spec.classroom_id)
    if len(spec.low) > max_dimensions:
        raise ValueError(
            f"a task space has at most {max_dimensions} dimensions, got {len(spec.low)}"
        )
    space = TaskSpace.from_bounds(spec.low, spec.high)
    reward_range = RewardRange.from_pair(spec.reward_range)
    names = tuple(spec.names) or tuple(f"x{i}" for i in range(space.dim))
    if len(names) != space.dim:
        raise ValueError(f"task space has {space.dim} dimensions but {len(names)} names")
    if len(set(names)) != len(names):
        twice = next(name for i, name in enumerate(names) if name in names[:i])
        raise ValueError(f"task dimension names must be distinct, got {shown(twice)} twice")
    for name in names:
        if not name or len(name) > 128:
            raise ValueError(f"task dimension names need 1 to 128 characters, got {shown(name)}")
    return ClassroomSpec(
        spec.classroom_id,
        names,
        tuple(space.low.tolist()),
        tuple(space.high.tolist()),
        (reward_range.low, reward_range.high),
    )


def checked_plan(
    plan: AssessmentPlan, classroom: ClassroomSpec, max_message_bytes: int
) -> AssessmentPlan:
    """An assessment plan a student of ``classroom`` can take, or a ``ValueError``.

    Its pre-test must fit in the answers that send it back: GetAssessmentPlan's plan (the
    tasks and both assessments) and GetPool's elder must each fit in one message of
    ``max_message_bytes`` (:func:`.limits.max_pretest_tasks`)."""
    if plan.pretest_grid < 1:
        raise ValueError(f"the assessment plan needs pretest_grid >= 1, got {plan.pretest_grid}")
    dim = classroom.dim
    tasks = plan.pretest_grid**dim
    if tasks > MAX_PRETEST_TASKS:
        raise ValueError(
            f"a pre-test grid of {plan.pretest_grid} points in {dim} dimensions "
            f"has more than {MAX_PRETEST_TASKS} tasks"
        )
    most = max_pretest_tasks(dim, max_message_bytes)
    if tasks > most:
        grid = 1
        while (grid + 1) ** dim <= most:
            grid += 1
        raise ValueError(
            f"a pre-test grid of {plan.pretest_grid} points in {dim} dimensions has "
            f"{tasks:,} tasks: its assessment plan with both assessments (about "
            f"{plan_bytes(tasks, dim):,} bytes) would not fit in the service's message "
            f"limit of {max_message_bytes:,} bytes, so it could never be sent back; at most "
            f"{most:,} tasks in {dim} dimensions (pretest_grid <= {grid})"
        )
    if plan.pretrain_episodes < 0:
        raise ValueError(f"pretrain_episodes must be >= 0, got {plan.pretrain_episodes}")
    if not isinstance(plan.kind, str) or not _KIND.fullmatch(plan.kind):
        raise ValueError(
            f"a student's kind is 0 to 64 characters from A-Z a-z 0-9 . _ -, got {shown(plan.kind)}"
        )
    return plan


def checked_kinds(kinds: Sequence[str]) -> tuple[str, ...]:
    """The kinds of ``FromClassroom.kinds``: at most :data:`.limits.MAX_KINDS`, each a
    valid kind (an AssessmentPlan's), or a ``ValueError``."""
    if len(kinds) > MAX_KINDS:
        raise ValueError(f"FromClassroom.kinds names at most {MAX_KINDS} kinds, got {len(kinds):,}")
    for kind in kinds:
        if not isinstance(kind, str) or not _KIND.fullmatch(kind):
            raise ValueError(
                f"FromClassroom.kinds: a kind is 0 to 64 characters from A-Z a-z 0-9 . _ -, "
                f"got {shown(kind)}"
            )
    return tuple(kinds)
