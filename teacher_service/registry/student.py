"""One student's live state and the mutations that keep it in step with its event log.

A :class:`Student` is owned by the registry's event loop: only the coroutine that holds
its :attr:`Student.turn` changes it (or reads it while a change may be running off the
loop, e.g. a refit in a thread). Each mutation returns the store operation it implies,
so that the caller queues exactly the events it applied (:mod:`.episodes`).
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import replace
from typing import Any

import numpy as np

from teacher_service.errors import FailedPreconditionError
from teacher_service.models import (
    FINAL,
    PRETEST,
    Assessment,
    AssessmentPlan,
    ClassroomSpec,
    CurriculumView,
    IssuedTask,
    PoolMember,
    StudentInfo,
    TeacherSpec,
)
from teacher_service.registry.dedup import Answers, Expired, Requests
from teacher_service.registry.limits import Limits
from teacher_service.registry.pool import FrozenElder, Pools, choice_of, classroom_of
from teacher_service.registry.store import Op, Store
from teacher_service.registry.validation import task_id
from teacher_service.registry.watchers import Watchers
from teacher_service.teachers import (
    Teacher,
    make_teacher,
    needs_classroom,
    teacher_hyperparameters,
)
from teacher_service.teachers.base import EpisodeData
from teacher_service.teachers.classroom import Elder, StoredPrior
from teacher_service.teachers.gmm_fit import Fitter
from teacher_service.teachers.prior import Prior

__all__ = ["Student", "new_teacher"]


class Student:
    """One student's teacher and bookkeeping (its event counter, the tasks issued and not
    reported yet, the latest that expired, its recent episodes, its retry caches)."""

    def __init__(
        self,
        key: int,
        classroom: ClassroomSpec,
        student_id: str,
        spec: TeacherSpec,
        prior_origin: str,
        teacher: Teacher,
        recent_kept: int,
        prior: StoredPrior | None = None,
        max_outstanding: int = Limits.max_outstanding_tasks,
    ) -> None:
        self.key = key
        self.prior = prior
        self.classroom = classroom
        self.student_id = student_id
        self.spec = spec
        self.prior_origin = prior_origin
        self.teacher = teacher
        self.turn = asyncio.Lock()
        """Held by the one request that may change (or read) this student now; FIFO, so
        a student's requests are applied in the order they arrived."""
        self.watchers = Watchers()
        self.last_write: asyncio.Future[None] | None = None
        """The commit of this student's latest queued events: a retry acknowledged from
        memory waits for it, so that nothing is acknowledged before it is durable."""
        self.seq = 0
        """Events logged so far (the ``seq`` of the latest)."""
        self.next_n = 0
        self.outstanding: dict[int, np.ndarray] = {}
        """Issued and not reported yet, oldest first (insertion order is issue order)."""
        self.max_outstanding = max_outstanding
        self.expired = Expired()
        """The latest tasks that expired unreported (:meth:`_expire_oldest`)."""
        self.answers = Answers()
        self.requests = Requests()
        self.recent: deque[tuple[np.ndarray, float]] = deque(maxlen=recent_kept)
        self.version = 0
        """The curriculum version clients see: one more on every refit or advance."""
        self.since_snapshot = 0
        """Events logged since the latest snapshot, live and replayed alike."""
        self.teacher_version = teacher.curriculum_version()
        self.deleted = False
        self.plan: AssessmentPlan | None = None
        """Its assessments (classroom teaching); None: it takes none."""
        self.assessments: dict[str, Assessment] = {}
        """The assessments taken, by kind (each kind is taken once)."""
        self.in_pool = False
        """It is an elder of its classroom's pool (the registry's pools say so)."""

    # -- mutations; each returns the store operation it implies --------------------

    def _logged(self) -> None:
        self.seq += 1
        self.since_snapshot += 1

    def _expire_oldest(self) -> int | None:
        """Make room for one more task: while the student holds ``max_outstanding``, its
        oldest outstanding task expires (abandoned: e.g. a stream opened, then dropped).
        The number of the newest task expired, if any.

        Part of the issue step itself: the issue event records how far it expired, and
        its replay (:meth:`replay_issue`) expires exactly the same tasks, whatever the
        limit of the run that replays it.
        """
        newest = None
        while self.outstanding and len(self.outstanding) >= self.max_outstanding:
            newest = next(iter(self.outstanding))
            self._expire(newest)
        return newest

    def _expire(self, n: int) -> None:
        del self.outstanding[n]
        self.expired.remember(n)

    def issue(self, request_id: str = "") -> tuple[IssuedTask, Op]:
        task = self.teacher.sample_task()
        n = self.next_n
        self.next_n += 1
        self._logged()
        expired_through = self._expire_oldest()
        self.outstanding[n] = task
        issued = IssuedTask(task_id(self.key, n), task.copy())
        if request_id:
            self.requests.remember(request_id, issued)
        return issued, Store.op_issue(self.key, self.seq, n, task, request_id, expired_through)

    def replay_issue(
        self, n: int, logged: np.ndarray, expired_through: int | None = None
    ) -> np.ndarray:
        """Re-issue logged task ``n`` on restart, expiring the outstanding tasks up to
        ``expired_through`` as the logged issue did; returns the task the teacher drew,
        which the caller checks against the ``logged`` one.

        The task kept outstanding is the logged one, the one the client holds: on
        another kind of CPU the teacher's draw can differ from it in the last bits
        (:meth:`TaskSpace.same_task_up_to_rounding`), and the report that comes back
        must find the task that was acknowledged.
        """
        task = self.teacher.sample_task()
        self.next_n = n + 1
        self._logged()
        if expired_through is not None:
            while self.outstanding and next(iter(self.outstanding)) <= expired_through:
                self._expire(next(iter(self.outstanding)))
        self.outstanding[n] = logged
        return task

    def apply_report(
        self, n: int, reward: float, next_n: int | None, episode: EpisodeData | None = None
    ) -> tuple[bool, Op]:
        """Apply the report of outstanding task ``n``; whether the curriculum changed.
        ``episode``: its episode data, for a teacher that ``needs_values`` (the caller
        logs it with :meth:`report_data_op`).

        May refit (:meth:`Teacher.next_update_refits`): the caller runs it off the loop then.
        """
        task = self.outstanding[n]
        # The reward was checked at the edge (check_reward); the task is the teacher's.
        self.teacher.learn_issued(task, reward, episode)  # ValueError: nothing changed
        del self.outstanding[n]
        self._logged()
        self.recent.append((task, reward))
        version = self.teacher.curriculum_version()
        changed = version != self.teacher_version
        if changed:
            self.teacher_version = version
            self.version += 1
        return changed, Store.op_report(self.key, self.seq, n, task, reward, next_n)

    def report_data_op(self, episode: EpisodeData) -> Op:
        """(Right after :meth:`apply_report` with ``episode``.) Its episode data, logged
        with the report event, so that replay applies it exactly so."""
        given = episode.initial_observation
        observation = np.asarray([] if given is None else given, dtype=np.float64).reshape(-1)
        values = episode.values
        estimates = None if values is None else np.asarray(values, dtype=np.float64)
        return Store.op_report_data(
            self.key, self.seq, int(episode.steps), observation, estimates, episode.success
        )

    def as_elder(self) -> Elder:
        """This student as an elder (classroom teaching), or
        :class:`FailedPreconditionError` saying what it lacks."""
        name = self.student_id
        if self.in_pool:
            raise FailedPreconditionError(f"student {name!r} is already in the pool")
        if self.plan is None:
            raise FailedPreconditionError(
                f"student {name!r} takes no assessments (it was added without an assessment "
                "plan), so it has no profiles to join the pool with"
            )
        missing = [kind for kind in (PRETEST, FINAL) if kind not in self.assessments]
        if missing:
            raise FailedPreconditionError(
                f"student {name!r} cannot join the pool before its "
                f"{' and '.join(missing)} assessment"
            )
        try:
            exported = self.teacher.export_prior()
        except ValueError as error:
            raise FailedPreconditionError(
                f"student {name!r} cannot join the pool: {error}"
            ) from None
        if not exported.gmms:
            raise FailedPreconditionError(
                f"student {name!r} cannot join the pool: its ALP-GMM has fitted no GMM yet "
                f"({self.teacher.episodes} episodes), so it has no curriculum to teach"
            )
        return Elder(
            name=name,
            prior=exported,
            pretest=self.assessments[PRETEST].returns,
            # The nominal pre-test episode: a new student's profile at its own
            # pretrain_episodes is compared with this one (a late pre-test is still its).
            pretest_episode=self.plan.pretrain_episodes,
            final=self.assessments[FINAL].returns,
        )

    def join_pool(self, pools: Pools, elder: Elder | FrozenElder) -> tuple[PoolMember, Op]:
        """Join its classroom's pool (:meth:`Pools.join`) as ``elder`` (from
        :meth:`as_elder`, frozen off the loop for a large one)."""
        kind = self.plan.kind if self.plan is not None else ""
        joined = pools.join(self.classroom, self.student_id, kind, self.teacher.episodes, elder)
        self.in_pool = True
        return joined

    def take_assessment(self, assessment: Assessment) -> tuple[bool, bool, Op]:
        """Record an assessment (validated by the caller); (curriculum changed, restart
        the learner). A classroom-again teacher's pre-test makes it choose its elder
        (``receive_pretest``, which raises ValueError changing nothing)."""
        restart = False
        if assessment.kind == PRETEST and self.teacher.takes_pretest:
            restart = self.teacher.receive_pretest(assessment.returns).restart_student
        self.assessments[assessment.kind] = assessment
        self._logged()
        version = self.teacher.curriculum_version()
        changed = version != self.teacher_version
        if changed:
            self.teacher_version = version
            self.version += 1
        op = Store.op_assess(
            self.key, self.seq, assessment.kind, assessment.episode, assessment.returns
        )
        return changed, restart, op

    def snapshot_state(self) -> dict[str, Any]:
        """Everything a restart needs to continue from here (to :func:`encode_state`);
        counts as a snapshot at the current ``seq``."""
        ns = np.array(sorted(self.outstanding), dtype=np.int64)
        tasks = np.array([self.outstanding[n] for n in ns], dtype=np.float64).reshape(
            len(ns), self.classroom.dim
        )
        self.since_snapshot = 0
        return {
            "teacher": self.teacher.state_dict(),
            "next_n": self.next_n,
            "version": self.version,
            "outstanding_n": ns,
            "outstanding_tasks": tasks,
            "expired_n": np.array(self.expired.numbers(), dtype=np.int64),
        }

    def load_snapshot(self, seq: int, state: dict[str, Any]) -> None:
        """The inverse of :meth:`snapshot_state` (on restart, before the log tail)."""
        self.teacher.load_state_dict(state["teacher"])
        self.seq = seq
        self.next_n = int(state["next_n"])
        self.version = int(state["version"])
        for n, task in zip(state["outstanding_n"], state["outstanding_tasks"], strict=True):
            self.outstanding[int(n)] = np.array(task, dtype=np.float64)
        for n in state.get("expired_n", ()):  # absent from snapshots older than expiry
            self.expired.remember(int(n))
        self.teacher_version = self.teacher.curriculum_version()

    # -- reads ---------------------------------------------------------------------

    def task_id_of(self, n: int) -> str:
        return task_id(self.key, n)

    def info(self) -> StudentInfo:
        # The factory's flat names (AGAIN nests its ALP-GMM's in hyperparameters()).
        effective = {**teacher_hyperparameters(self.spec.algorithm), **self.spec.hyperparameters}
        hyper = {k: v for k, v in effective.items() if v is not None}
        return StudentInfo(
            self.classroom.classroom_id,
            self.student_id,
            replace(self.spec, hyperparameters=hyper),
            self.teacher.episodes,
            self.next_n,
            len(self.outstanding),
            self.prior_origin,
            assessments=self.plan,
            in_pool=self.in_pool,
        )

    def view(self, recent_limit: int, recent_kept: int) -> CurriculumView:
        limit = max(0, min(int(recent_limit), recent_kept))
        recent = list(self.recent)[-limit:] if limit else []
        dim = self.classroom.dim
        return CurriculumView(
            self.classroom.classroom_id,
            self.student_id,
            self.teacher.curriculum_state(),
            np.array([t for t, _ in recent], dtype=np.float64).reshape(len(recent), dim),
            np.array([r for _, r in recent], dtype=np.float64),
            self.next_n,
            self.version,
            choice_of(self.teacher),
        )


def new_teacher(
    classroom: ClassroomSpec,
    spec: TeacherSpec,
    prior: StoredPrior | None,
    fitter: Fitter | None = None,
) -> Teacher:
    """The teacher ``spec`` describes on ``classroom``'s task space (ValueError if bad)."""
    # A classroom-again student's stored prior is the pool it was added with.
    elders = classroom_of(prior) if needs_classroom(spec.algorithm) else None
    try:
        teacher = make_teacher(
            spec.algorithm,
            classroom.low,
            classroom.high,
            spec.seed,
            classroom.reward_range,
            prior=prior if isinstance(prior, Prior) else None,
            classroom=elders,
            **spec.hyperparameters,
        )
    except TypeError as error:  # e.g. a vector given for a number
        raise ValueError(f"invalid hyperparameters for {spec.algorithm!r}: {error}") from None
    if fitter is not None:
        teacher.use_fitter(fitter)
    return teacher
