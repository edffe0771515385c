"""The bounds one service enforces, so that one misbehaving client cannot exhaust it."""

from __future__ import annotations

from dataclasses import dataclass

from teacher_service.teachers.classroom import MAX_PRETEST_TASKS

__all__ = [
    "ANSWERS_KEPT",
    "EXPIRED_KEPT",
    "MAX_KINDS",
    "MAX_MESSAGE_BYTES",
    "Limits",
    "max_pretest_tasks",
    "plan_bytes",
]

ANSWERS_KEPT = 1024
"""Recent answers a student remembers, to answer retries (see :mod:`.dedup`)."""

EXPIRED_KEPT = 1024
"""Task numbers of the latest expired tasks a student remembers (see :mod:`.dedup`), to
answer their late reports FAILED_PRECONDITION; saved in its snapshots."""

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
"""The default largest message the service sends or receives (16 MiB, as the clients)."""

MAX_KINDS = 64
"""Kinds a classroom-again student may name in ``FromClassroom.kinds``."""

_PLAN_OVERHEAD_BYTES = 512
"""More than an AssessmentPlan's fields other than its values take (ids of 64 characters,
counts, the two assessments' headers: about 150 bytes)."""


def plan_bytes(tasks: int, dim: int) -> int:
    """An upper bound of the size of the AssessmentPlan that GetAssessmentPlan sends for
    a pre-test of ``tasks`` tasks in ``dim`` dimensions once both assessments are taken:
    the tasks (``dim`` values each) and two profiles, 8 bytes a value. One elder of the
    pool (its two profiles) is smaller still."""
    return 8 * tasks * (dim + 2) + _PLAN_OVERHEAD_BYTES


def max_pretest_tasks(dim: int, max_message_bytes: int) -> int:
    """The most pre-test tasks in ``dim`` dimensions whose plan (:func:`plan_bytes`) fits
    in a message of ``max_message_bytes`` (and at most the teachers' 10**6)."""
    fits = (max_message_bytes - _PLAN_OVERHEAD_BYTES) // (8 * (dim + 2))
    return max(0, min(MAX_PRETEST_TASKS, fits))


@dataclass(frozen=True)
class Limits:
    """Bounds that keep one misbehaving client from exhausting the server."""

    max_outstanding_tasks: int = 1024
    """Tasks a student may hold without reporting them: issuing one more expires the
    oldest (:meth:`Student.issue`; the issue event records it, so a replay under another
    limit expires the same tasks)."""
    max_dimensions: int = 64
    """Task-space dimensions of a classroom."""
    max_students: int = 100_000
    """Students in the whole service."""
    recent_kept: int = 500
    """Recent episodes kept per student for GetCurriculumState."""
    snapshot_every: int = 500
    """Events (issues and reports) between snapshots when the curriculum does not change."""
    commit_timeout_s: float = 30.0
    """How long a blocking caller (:class:`BlockingRegistry`) waits for a call."""
    max_message_bytes: int = MAX_MESSAGE_BYTES
    """The largest message the service sends or receives (grpc's max send and receive
    message length). What it accepts is bounded so that every answer fits: a pre-test
    only if its assessment plan does (:func:`max_pretest_tasks`); GetPool pages."""
