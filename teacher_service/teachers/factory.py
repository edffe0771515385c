"""``make_teacher``: one entry point for every curriculum algorithm by name."""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

import numpy as np

from teacher_service.teachers.again import AGAINPoolTeacher, AGAINRewardTeacher, AGAINTimeTeacher
from teacher_service.teachers.alp_gmm import ALPGMMTeacher
from teacher_service.teachers.base import Teacher
from teacher_service.teachers.classroom_again import ClassroomAGAINTeacher
from teacher_service.teachers.hyperparameters import check_hyperparameters
from teacher_service.teachers.niches import INPoolTeacher, INRewardTeacher, INTimeTeacher
from teacher_service.teachers.oracle import OracleTeacher
from teacher_service.teachers.prior import Prior
from teacher_service.teachers.random_teacher import RandomTeacher
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = [
    "BEFORE_REFERENCE_CHECK",
    "TEACHERS",
    "TEACHER_NAMES",
    "make_teacher",
    "needs_classroom",
    "needs_prior",
    "teacher_hyperparameters",
]

TEACHERS: dict[str, type[Teacher]] = {
    cls.name: cls
    for cls in (
        RandomTeacher,
        OracleTeacher,
        ALPGMMTeacher,
        INPoolTeacher,
        INTimeTeacher,
        INRewardTeacher,
        AGAINPoolTeacher,
        AGAINTimeTeacher,
        AGAINRewardTeacher,
        ClassroomAGAINTeacher,
    )
}
TEACHER_NAMES: tuple[str, ...] = tuple(TEACHERS)

_COMMON = ("low", "high", "seed", "reward_range", "prior", "classroom")

BEFORE_REFERENCE_CHECK: dict[str, dict[str, Any]] = {
    "oracle": {"std": 0.05, "n_steps": 50, "advance_on_tie": False},
    "in-p": {"reward_window": 50},
    "in-t": {"reward_window": 50},
    "in-r": {"reward_window": 50, "advance_on_tie": True},
    "again-p": {"reward_window": 50},
    "again-t": {"reward_window": 50},
    "again-r": {"reward_window": 50, "advance_on_tie": True, "stop_at_end": False},
}
"""Per teacher, the hyperparameters whose default changed when the teachers were checked
against the reference code (docs/reference-fidelity.md), with the value that students
created before then ran with. The store pins them on such students (schema 2 -> 3) so
that they continue exactly."""


def _teacher_class(name: str) -> type[Teacher]:
    try:
        return TEACHERS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown teacher {name!r}; choose one of: {', '.join(TEACHER_NAMES)}"
        ) from None


def needs_prior(name: str) -> bool:
    """True for IN and AGAIN teachers, which distil a first run's prior."""
    return "prior" in inspect.signature(_teacher_class(name).__init__).parameters


def needs_classroom(name: str) -> bool:
    """True for classroom teachers (classroom-again), which choose a prior among the
    elders of a classroom (Meta-ACL) instead of taking one prior."""
    return "classroom" in inspect.signature(_teacher_class(name).__init__).parameters


def teacher_hyperparameters(name: str) -> dict[str, Any]:
    """The named hyperparameters of teacher ``name`` with their (paper) defaults."""
    parameters = inspect.signature(_teacher_class(name).__init__).parameters
    return {
        key: p.default
        for key, p in parameters.items()
        if key != "self" and key not in _COMMON and p.default is not inspect.Parameter.empty
    }


def make_teacher(
    name: str,
    low: Sequence[float] | np.ndarray,
    high: Sequence[float] | np.ndarray,
    seed: int,
    reward_range: Sequence[float] = PAPER_REWARD_RANGE,
    prior: Prior | None = None,
    classroom: Sequence[Any] | None = None,
    **hyperparameters: Any,
) -> Teacher:
    """Build teacher ``name`` (one of :data:`TEACHER_NAMES`) on the box ``[low, high]``.

    ``prior`` (the first run's ``export_prior()``) is required by IN/AGAIN teachers and
    refused by the others; ``classroom`` (a list of
    :class:`~teacher_service.teachers.classroom.Elder` or their ``to_dict()``) likewise
    for classroom-again, which takes no single prior; ``hyperparameters`` override the
    paper's defaults (see
    :func:`teacher_hyperparameters`), each checked against its type and range
    (:mod:`teacher_service.teachers.hyperparameters`). Every problem raises a
    ``ValueError`` that names it.
    """
    cls = _teacher_class(name)
    known = teacher_hyperparameters(name)
    unknown = sorted(set(hyperparameters) - set(known))
    if unknown:
        raise ValueError(
            f"unknown hyperparameter(s) {', '.join(unknown)} for teacher {name!r}; "
            f"it takes: {', '.join(known) or 'none'}"
        )
    hyperparameters = check_hyperparameters(hyperparameters, dim=np.asarray(low).size)
    if needs_classroom(name):
        if prior is not None:
            raise ValueError(
                f"teacher {name!r} takes a classroom, not a prior: it chooses its prior "
                "among the classroom's elders"
            )
        return cls(low, high, seed, reward_range, classroom=classroom, **hyperparameters)  # type: ignore[call-arg]
    if classroom is not None:
        raise ValueError(f"teacher {name!r} takes no classroom; only classroom-again does")
    if needs_prior(name):
        return cls(low, high, seed, reward_range, prior=prior, **hyperparameters)  # type: ignore[call-arg]
    if prior is not None:
        raise ValueError(f"teacher {name!r} takes no prior; only IN and AGAIN teachers do")
    return cls(low, high, seed, reward_range, **hyperparameters)
