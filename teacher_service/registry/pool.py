"""Each classroom's pool of elders (Meta-ACL's AGAIN; docs/classroom-teaching.md).

An elder is a student the classroom has trained, frozen as it was when it joined: the
C_raw/R_raw of its ALP-GMM run (``export_prior()``), its pre-test profile and its final
profile (:class:`~teacher_service.teachers.classroom.Elder`). A student joins when its
final assessment arrives (if its plan says ``join_pool``) or when it is marked
(``AddToPool``). The pool only grows, in the order students joined; it is stored in the
``pool`` table in the same transaction as the event or request that made a student join.

A classroom-again student takes the pool as it is when it is added (restricted to some
kinds, and to elders whose pre-test was taken as its own will be: on its ``pretest_grid``
after its ``pretrain_episodes``), and keeps that copy for its life: its teacher's state
is tied to its classroom (a fingerprint), so a restart must rebuild it with the very
same elders. The copy is stored as the student's prior (a
:class:`~teacher_service.teachers.classroom.FrozenPool`).

On the registry's event loop only.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from teacher_service.errors import FailedPreconditionError
from teacher_service.models import FINAL, PRETEST, ClassroomChoice, Neighbour, PoolMember
from teacher_service.store import Op, Store
from teacher_service.teachers.classroom import Elder, FrozenPool, StoredPrior
from teacher_service.teachers.classroom_again import ClassroomAGAINTeacher
from teacher_service.teachers.task_space import RewardRange

if TYPE_CHECKING:
    from teacher_service.registry.student import Student

__all__ = ["Pools", "choice_of", "classroom_of", "elder_of", "pretest_grid_of"]

log = logging.getLogger("teacher_service")


def classroom_of(prior: StoredPrior | None) -> list[Elder] | None:
    """The elders of a stored classroom-again prior (a :class:`FrozenPool`), else None."""
    return list(prior.elders) if isinstance(prior, FrozenPool) else None


def _member(
    student_id: str, kind: str, position: int, episodes: int, elder: Elder, scale: Any
) -> PoolMember:
    """The pool's record of ``elder``: its stored form and its profiles' scores."""
    reward_range = RewardRange.from_pair(scale)
    return PoolMember(
        student_id,
        kind,
        position,
        episodes,
        elder.to_dict(),
        sum(reward_range.normalise(float(r)) for r in elder.pretest),
        sum(reward_range.normalise(float(r)) for r in elder.final),
        len(elder.prior.gmms),
    )


class Pools:
    """Every classroom's pool, read from the store at start and kept in step with it."""

    def __init__(
        self,
        rows: Sequence[tuple[str, int, str, str, int, Any]],
        reward_ranges: dict[str, tuple[float, float]],
    ) -> None:
        self._pools: dict[str, list[PoolMember]] = {}
        self._next: dict[str, int] = {}
        """Each classroom's next position (past every stored row, damaged or not)."""
        self._unreadable: dict[str, set[str]] = {}
        """Students whose stored pool row cannot be read: they stay out of the pool
        (and cannot join again: their row is kept for a person to repair)."""
        self._elders: dict[tuple[str, str], Elder] = {}
        """Each member's elder, parsed once (when read from the store, or when it
        joined), for the students that freeze the pool."""
        for cid, position, sid, kind, episodes, elder in rows:
            if cid not in reward_ranges:
                continue  # its classroom row is gone (cannot happen through the service)
            self._next[cid] = max(self._next.get(cid, 0), position + 1)
            try:
                parsed = Elder.from_dict(elder)
                member = _member(sid, kind, position, episodes, parsed, reward_ranges[cid])
                self._elders[cid, sid] = parsed
            except (KeyError, TypeError, ValueError, OverflowError):  # e.g. Infinity read as int
                log.error(
                    "the pool of classroom %r has an unreadable elder %r at position %d; "
                    "it is left out, its row kept as it is",
                    cid,
                    sid,
                    position,
                )
                self._unreadable.setdefault(cid, set()).add(sid)
                continue
            self._pools.setdefault(cid, []).append(member)

    def members(self, classroom_id: str) -> list[PoolMember]:
        return list(self._pools.get(classroom_id, ()))

    def has(self, classroom_id: str, student_id: str) -> bool:
        """Whether the student has a pool row (an unreadable one included)."""
        if student_id in self._unreadable.get(classroom_id, ()):
            return True
        return any(m.student_id == student_id for m in self._pools.get(classroom_id, ()))

    def forget(self, classroom_id: str) -> None:
        for table in (self._pools, self._next, self._unreadable):
            table.pop(classroom_id, None)
        for key in [key for key in self._elders if key[0] == classroom_id]:
            del self._elders[key]

    def join(self, student: Student, elder: Elder) -> tuple[PoolMember, Op]:
        """Append ``student`` as an elder; the store operation to commit with it."""
        cid = student.classroom.classroom_id
        members = self._pools.setdefault(cid, [])
        kind = student.plan.kind if student.plan is not None else ""
        # As read back from the store, so that a student frozen now and one rebuilt from
        # the file after a restart hold the very same elders.
        frozen = Elder.from_dict(elder.to_dict())
        position = self._next.get(cid, 0)
        self._next[cid] = position + 1
        member = _member(
            student.student_id,
            kind,
            position,
            student.teacher.episodes,
            frozen,
            student.classroom.reward_range,
        )
        members.append(member)
        self._elders[cid, member.student_id] = frozen
        student.in_pool = True
        op = Store.op_join_pool(
            cid, member.position, member.student_id, kind, member.episodes, member.elder
        )
        return member, op

    def frozen_for(
        self,
        classroom_id: str,
        kinds: Sequence[str],
        pretest_grid: int,
        pretrain_episodes: int,
        dim: int,
    ) -> FrozenPool:
        """The stored prior of a new classroom-again student: the elders of ``kinds``
        (every kind when empty) whose pre-test was taken as the student's will be (on a
        grid of ``pretest_grid`` points per dimension after ``pretrain_episodes``), since
        only profiles of the same tasks at the same episode can be compared."""
        members = self.members(classroom_id)
        if not members:
            raise FailedPreconditionError(
                f"the pool of classroom {classroom_id!r} is empty: train students with an "
                "assessment plan that joins the pool (or mark them with AddToPool) first"
            )
        wanted = set(kinds)
        of_kind = [m for m in members if not wanted or m.kind in wanted]
        if not of_kind:
            known = sorted({m.kind for m in members})
            raise FailedPreconditionError(
                f"the pool of classroom {classroom_id!r} has no elder of the kinds "
                f"{sorted(wanted)}; its kinds are {known}"
            )
        setting = {
            m.student_id: (
                pretest_grid_of(self._elders[classroom_id, m.student_id].pretest.size, dim),
                m.pretest_episode,
            )
            for m in of_kind
        }
        ours = (pretest_grid, pretrain_episodes)
        comparable = [m for m in of_kind if setting[m.student_id] == ours]
        if not comparable:
            which = f"kinds {sorted(wanted)} of " if wanted else ""
            raise FailedPreconditionError(
                _mismatch(f"the elders of {which}classroom {classroom_id!r}", ours, setting)
            )
        elders = tuple(self._elders[classroom_id, m.student_id] for m in comparable)
        return FrozenPool(tuple(sorted(wanted)), elders)


def pretest_grid_of(size: int, dim: int) -> int:
    """The ``pretest_grid`` of a pre-test profile of ``size`` returns in ``dim``
    dimensions (an elder stores its profile, not its grid: ``size = pretest_grid ** dim``);
    0 if no grid has that many tasks."""
    guess = round(size ** (1 / dim)) if size and dim > 0 else 0
    for grid in (guess - 1, guess, guess + 1):
        if grid >= 1 and grid**dim == size:
            return grid
    return 0


def _mismatch(elders: str, ours: tuple[int, int], setting: dict[str, tuple[int, int]]) -> str:
    """Why no elder is comparable with a new student, naming the hyperparameters to set:
    a classroom-again student's pre-test follows its hyperparameters alone, so a new user
    who passes the elders' AssessmentPlan (and no hyperparameters) must be told so."""
    names = ("pretest_grid", "pretrain_episodes")
    counts = Counter(setting.values())
    theirs = "; ".join(
        f"pretest_grid = {grid}, pretrain_episodes = {episodes} ({n} elder{'s' * (n != 1)})"
        for (grid, episodes), n in counts.most_common()
    )
    target = counts.most_common(1)[0][0]
    fix = ", ".join(
        f"{name}={value}"
        for name, value, own in zip(names, target, ours, strict=True)
        if value != own
    )
    return (
        f"this classroom-again student's pre-test would not be comparable with its elders': "
        f"its hyperparameters say pretest_grid = {ours[0]}, pretrain_episodes = {ours[1]}; "
        f"{elders} took theirs with {theirs}. Its pre-test follows its hyperparameters "
        f"(an AssessmentPlan does not set it): add it with the hyperparameters {fix}"
    )


def elder_of(student: Student) -> Elder:
    """``student`` as an elder, or :class:`FailedPreconditionError` saying what it lacks."""
    name = student.student_id
    if student.in_pool:
        raise FailedPreconditionError(f"student {name!r} is already in the pool")
    if student.plan is None:
        raise FailedPreconditionError(
            f"student {name!r} takes no assessments (it was added without an assessment "
            "plan), so it has no profiles to join the pool with"
        )
    missing = [kind for kind in (PRETEST, FINAL) if kind not in student.assessments]
    if missing:
        raise FailedPreconditionError(
            f"student {name!r} cannot join the pool before its {' and '.join(missing)} assessment"
        )
    try:
        exported = student.teacher.export_prior()
    except ValueError as error:
        raise FailedPreconditionError(f"student {name!r} cannot join the pool: {error}") from None
    if not exported.gmms:
        raise FailedPreconditionError(
            f"student {name!r} cannot join the pool: its ALP-GMM has fitted no GMM yet "
            f"({student.teacher.episodes} episodes), so it has no curriculum to teach"
        )
    return Elder(
        name=name,
        prior=exported,
        pretest=student.assessments[PRETEST].returns,
        # The nominal pre-test episode: a new student's profile at its own
        # pretrain_episodes is compared with this one (a late pre-test is still its).
        pretest_episode=student.plan.pretrain_episodes,
        final=student.assessments[FINAL].returns,
    )


def choice_of(teacher: object) -> ClassroomChoice | None:
    """A classroom-again teacher's classroom and choice, for ``GetCurriculumState``."""
    if not isinstance(teacher, ClassroomAGAINTeacher):
        return None
    report = teacher.classroom_report()
    base = ClassroomChoice(
        elders=tuple(report["elders"]),
        excluded=dict(report["excluded"]),
        k=teacher.k,
        pretrain_episodes=teacher.pretrain_episodes,
        pretest_due=teacher.pretest_due,
    )
    selection = teacher.selection
    if selection is None or teacher.pretest_episode is None:
        return base
    neighbours = tuple(
        Neighbour(teacher.classroom[i].name, float(d), float(s))
        for i, d, s in zip(selection.neighbours, selection.distances, selection.scores, strict=True)
    )
    return replace(
        base,
        pretest_due=False,
        elder=selection.name,
        pretest_episode=teacher.pretest_episode,
        neighbours=neighbours,
    )
