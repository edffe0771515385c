"""``make_teacher``: one entry point for every curriculum algorithm by name."""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from teacher_service.errors import shown, shown_all
from teacher_service.teachers.adr import ADRTeacher
from teacher_service.teachers.again import AGAINPoolTeacher, AGAINRewardTeacher, AGAINTimeTeacher
from teacher_service.teachers.alp_gmm import ALPGMMTeacher
from teacher_service.teachers.base import Teacher
from teacher_service.teachers.classroom_again import ClassroomAGAINTeacher
from teacher_service.teachers.covar_gmm import CovarGMMTeacher
from teacher_service.teachers.goal_gan import GoalGANTeacher
from teacher_service.teachers.hyperparameters import check_hyperparameters
from teacher_service.teachers.niches import INPoolTeacher, INRewardTeacher, INTimeTeacher
from teacher_service.teachers.oracle import OracleTeacher
from teacher_service.teachers.prior import Prior
from teacher_service.teachers.random_teacher import RandomTeacher
from teacher_service.teachers.riac import RIACTeacher
from teacher_service.teachers.self_paced import SelfPacedTeacher
from teacher_service.teachers.setter_solver import SetterSolverTeacher
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = [
    "BASELINE",
    "BEFORE_REFERENCE_CHECK",
    "CLASSROOM",
    "FIRST_RUN",
    "REGISTRATIONS",
    "ROLES",
    "SECOND_RUN",
    "TEACHERS",
    "TEACHER_NAMES",
    "Registration",
    "make_teacher",
    "needs_classroom",
    "needs_prior",
    "register_teacher",
    "role_of",
    "teacher_hyperparameters",
    "teachers_with_role",
]

BASELINE = "baseline"
"""A single run of budget K, no prior (Random, Oracle; TeachMyAgent's set)."""
FIRST_RUN = "first run"
"""The AGAIN protocol's first run (Sec. 3): its GMMs up to K/2 are the prior."""
SECOND_RUN = "second run"
"""IN / AGAIN: K/2 steps from the first run's prior, fresh or fine-tuned (Sec. 3)."""
CLASSROOM = "classroom"
"""Classroom teaching: the prior is chosen among a classroom's elders (Meta-ACL)."""
ROLES = (BASELINE, FIRST_RUN, SECOND_RUN, CLASSROOM)

_VARIANTS = {BASELINE: 1, FIRST_RUN: 1, SECOND_RUN: 2, CLASSROOM: 2}
"""How many conditions a teacher of each role makes: second runs are fresh or fine-tuned,
classroom teachers have their mismatched control."""


@dataclass(frozen=True)
class Registration:
    """What the rest of the system knows of a teacher besides its class: its role in an
    experiment and the seeds its conditions own."""

    cls: type[Teacher]
    role: str
    """One of :data:`ROLES`."""
    seed_slots: tuple[int, ...]
    """The children of every seed's ``SeedSequence`` that this teacher's conditions own,
    for ever: (plain,) for a baseline or the first run, (fresh, fine-tune) for a second
    run, (plain, mismatched) for a classroom teacher. A new teacher takes unused slots, so
    registering it never moves the seeds of an existing condition (a test pins them)."""

    @property
    def name(self) -> str:
        return self.cls.name


REGISTRATIONS: dict[str, Registration] = {}
"""Every teacher by name, in registration order (the order of :data:`TEACHER_NAMES`)."""
TEACHERS: dict[str, type[Teacher]] = {}


def register_teacher(cls: type[Teacher], role: str, seed_slots: Sequence[int]) -> Registration:
    """Make teacher ``cls`` (its ``name``) known to the factory, the service and the
    orchestrator: a new teacher is its module, this call and its tests."""
    slots = tuple(int(slot) for slot in seed_slots)
    if role not in ROLES:
        raise ValueError(f"teacher {cls.name!r}: role {role!r} is not one of {ROLES}")
    if cls.name in REGISTRATIONS:
        raise ValueError(f"a teacher named {cls.name!r} is registered already")
    if len(slots) != _VARIANTS[role]:
        raise ValueError(
            f"teacher {cls.name!r}: a {role} owns {_VARIANTS[role]} seed slot(s), got {slots}"
        )
    takes = {SECOND_RUN: "prior", CLASSROOM: "classroom"}.get(role)
    if takes and takes not in inspect.signature(cls.__init__).parameters:
        raise ValueError(f"teacher {cls.name!r}: a {role} teacher takes a {takes!r} argument")
    taken = {slot: r.name for r in REGISTRATIONS.values() for slot in r.seed_slots}
    clash = [slot for slot in slots if slot in taken or slot < 0]
    if clash or len(set(slots)) != len(slots):
        owners = ", ".join(f"{slot} by {taken[slot]!r}" for slot in clash if slot in taken)
        raise ValueError(
            f"teacher {cls.name!r}: seed slots {slots} must be distinct, >= 0 and free "
            f"(taken: {owners or 'none'}); the next free slot is {max(taken, default=-1) + 1}"
        )
    registration = Registration(cls, role, slots)
    REGISTRATIONS[cls.name] = registration
    TEACHERS[cls.name] = cls
    return registration


# The slots are those of the conditions' places when they were a list (Table 1 from
# AGAIN-R down to Random, then classroom teaching): the seeds of every run ever made.
register_teacher(RandomTeacher, BASELINE, (14,))
register_teacher(OracleTeacher, BASELINE, (13,))
register_teacher(ALPGMMTeacher, FIRST_RUN, (12,))
register_teacher(INPoolTeacher, SECOND_RUN, (10, 11))
register_teacher(INTimeTeacher, SECOND_RUN, (8, 9))
register_teacher(INRewardTeacher, SECOND_RUN, (6, 7))
register_teacher(AGAINPoolTeacher, SECOND_RUN, (4, 5))
register_teacher(AGAINTimeTeacher, SECOND_RUN, (2, 3))
register_teacher(AGAINRewardTeacher, SECOND_RUN, (0, 1))
register_teacher(ClassroomAGAINTeacher, CLASSROOM, (15, 16))
# TeachMyAgent's baselines (Romac et al. 2021), slots assigned in issue 23.
register_teacher(ADRTeacher, BASELINE, (17,))
register_teacher(CovarGMMTeacher, BASELINE, (18,))
register_teacher(RIACTeacher, BASELINE, (19,))
# TeachMyAgent's Self-Paced (SPDL), slot assigned in issue 23.
register_teacher(SelfPacedTeacher, BASELINE, (20,))
# TeachMyAgent's GoalGAN and Setter-Solver, slots assigned in issue 23.
register_teacher(GoalGANTeacher, BASELINE, (21,))
register_teacher(SetterSolverTeacher, BASELINE, (22,))
TEACHER_NAMES: tuple[str, ...] = tuple(TEACHERS)
"""The teachers registered when this module was imported (see :func:`register_teacher`)."""


def role_of(name: str) -> str:
    """Teacher ``name``'s role (:data:`ROLES`); ValueError naming the teachers if unknown."""
    return _registration(name).role


def teachers_with_role(role: str) -> tuple[str, ...]:
    """The names of the registered teachers of ``role``, in registration order."""
    return tuple(name for name, r in REGISTRATIONS.items() if r.role == role)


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


def _registration(name: str) -> Registration:
    try:
        return REGISTRATIONS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown teacher {shown(name)}; choose one of: {', '.join(REGISTRATIONS)}"
        ) from None


def _teacher_class(name: str) -> type[Teacher]:
    return _registration(name).cls


def needs_prior(name: str) -> bool:
    """True for IN and AGAIN teachers (second runs), which distil a first run's prior."""
    return role_of(name) == SECOND_RUN


def needs_classroom(name: str) -> bool:
    """True for classroom teachers (classroom-again), which choose a prior among the
    elders of a classroom (Meta-ACL) instead of taking one prior."""
    return role_of(name) == CLASSROOM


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
            f"unknown hyperparameter(s) {shown_all(unknown)} for teacher {name!r}; "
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
