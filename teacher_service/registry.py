"""Classrooms and their students: the one object that holds the service's state.

Each student owns a teacher, a lock and a little bookkeeping (its event counter, the
tasks issued and not reported yet, its recent episodes). A request locks only its own
student, so one student's ALP-GMM refit (10-100 ms inside ``update``) never blocks
another student's requests; the registry-wide lock guards only the dictionaries of
classrooms and students.

Durability protocol, per request: under the student's lock, validate, apply to the
teacher, and queue the matching events (and a snapshot after a refit) with the store;
then release the lock and wait for the group commit before acknowledging. The store's
queue is FIFO, so a later request of the same student that saw this state commits after
it; a duplicate report waits on the student's latest write for the same reason.

The ``*_nowait`` methods stop before that wait and return the store's ticket, for the
asyncio server (:mod:`teacher_service.servicer`), which awaits it instead; with
``blocking=False`` they raise :class:`Busy`, changing nothing, rather than wait for a
student's lock or run a refit or a snapshot on the event loop.
"""

from __future__ import annotations

import logging
import math
import re
import threading
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from teacher_service.errors import (
    AlreadyExistsError,
    FailedPreconditionError,
    NotFoundError,
    ResourceExhaustedError,
    StoreError,
    UnavailableError,
)
from teacher_service.models import (
    ClassroomInfo,
    ClassroomSpec,
    CurriculumView,
    IssuedTask,
    ReportAck,
    StudentInfo,
    TeacherSpec,
)
from teacher_service.offload import RefitPool, will_refit
from teacher_service.store import ISSUE, REPORT, Op, Store, StudentRow, Ticket
from teacher_service.teachers import (
    Teacher,
    decode_state,
    encode_state,
    make_teacher,
    needs_prior,
    teacher_hyperparameters,
)
from teacher_service.teachers.task_space import RewardRange, TaskSpace

__all__ = ["Busy", "Limits", "Registry"]

log = logging.getLogger("teacher_service")

_ID = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
_TASK_ID = re.compile(r"^t(\d{1,18})\.(\d{1,18})$")
_ANSWERS_KEPT = 1024


@dataclass(frozen=True)
class Limits:
    """Bounds that keep one misbehaving client from exhausting the server."""

    max_outstanding_tasks: int = 1024
    """Tasks a student may hold without reporting them."""
    max_dimensions: int = 64
    """Task-space dimensions of a classroom."""
    max_students: int = 100_000
    """Students in the whole service."""
    recent_kept: int = 500
    """Recent episodes kept per student for GetCurriculumState."""
    snapshot_every: int = 500
    """Events between snapshots when the curriculum does not change."""
    commit_timeout_s: float = 30.0
    """How long a request waits for its group commit."""


def check_id(kind: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(
            f"{kind} id must be 1 to 128 characters from A-Z a-z 0-9 . _ -, got {value!r}"
        )
    return value


def task_id(key: int, n: int) -> str:
    return f"t{key}.{n}"


class _Student:
    """One student's live state; every field is guarded by ``lock``."""

    def __init__(
        self,
        key: int,
        classroom: ClassroomSpec,
        student_id: str,
        spec: TeacherSpec,
        prior_origin: str,
        teacher: Teacher,
        recent_kept: int,
        prior: dict[str, Any] | None = None,
    ) -> None:
        self.key = key
        self.prior = prior
        self.classroom = classroom
        self.student_id = student_id
        self.spec = spec
        self.prior_origin = prior_origin
        self.teacher = teacher
        self.lock = threading.Lock()
        self.watchers: dict[object, tuple[int, Callable[[CurriculumView | None], None]]] = {}
        """WatchCurriculum subscribers: (recent_limit, deliver), see :meth:`Registry.watch`."""
        self.seq = 0
        self.next_n = 0
        self.outstanding: dict[int, np.ndarray] = {}
        self.answers: OrderedDict[int, int] = OrderedDict()
        self.requests: OrderedDict[str, IssuedTask] = OrderedDict()
        """The task issued for each recent SampleTask ``request_id`` (retries get it again)."""
        self.recent: deque[tuple[np.ndarray, float]] = deque(maxlen=recent_kept)
        self.version = 0
        self.since_snapshot = 0
        self.marker = _marker(teacher)
        self.deleted = False

    # -- mutations (lock held); each returns the store ops it implies --------------

    def issue(self, request_id: str = "") -> tuple[IssuedTask, Op]:
        task = self.teacher.sample_task()
        n = self.next_n
        self.next_n += 1
        self.seq += 1
        self.outstanding[n] = task
        issued = IssuedTask(task_id(self.key, n), task.copy())
        if request_id:
            self.remember_request(request_id, issued)
        return issued, Store.op_issue(self.key, self.seq, n, task, request_id)

    def remember_request(self, request_id: str, issued: IssuedTask) -> None:
        self.requests[request_id] = issued
        if len(self.requests) > _ANSWERS_KEPT:
            self.requests.popitem(last=False)

    def apply_report(self, n: int, reward: float, next_n: int | None) -> tuple[bool, Op]:
        task = self.outstanding[n]
        self.teacher.update(task, reward)  # raises ValueError, changing nothing
        del self.outstanding[n]
        self.seq += 1
        self.recent.append((task, reward))
        marker = _marker(self.teacher)
        changed = marker != self.marker
        if changed:
            self.marker = marker
            self.version += 1
        return changed, Store.op_report(self.key, self.seq, n, task, reward, next_n)

    def snapshot_op(self) -> Op:
        ns = np.array(sorted(self.outstanding), dtype=np.int64)
        tasks = np.array([self.outstanding[n] for n in ns], dtype=np.float64).reshape(
            len(ns), self.classroom.dim
        )
        state = {
            "teacher": self.teacher.state_dict(),
            "next_n": self.next_n,
            "version": self.version,
            "outstanding_n": ns,
            "outstanding_tasks": tasks,
        }
        self.since_snapshot = 0
        return Store.op_snapshot(self.key, self.seq, encode_state(state))

    def remember_answer(self, reported: int, issued: int) -> None:
        self.answers[reported] = issued
        if len(self.answers) > _ANSWERS_KEPT:
            self.answers.popitem(last=False)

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
        )


def _marker(teacher: Teacher) -> tuple[Any, ...]:
    """What changes on a refit or a curriculum advance (compared after every report).

    ``curriculum_state()`` builds every Gaussian view (about 60 us for ALP-GMM), so the
    known teachers' counters are read directly; the test suite checks that this agrees
    with ``curriculum_state()`` for every teacher.
    """
    alp_gmm = getattr(teacher, "alp_gmm", teacher)  # AGAIN wraps an ALP-GMM
    fits = getattr(alp_gmm, "fits", None)
    curriculum = getattr(teacher, "curriculum", None)
    index = getattr(curriculum, "index", None)
    step = getattr(teacher, "step", None)  # the Oracle's position
    if isinstance(fits, list) and (curriculum is None or isinstance(index, int | np.integer)):
        # AGAIN-R's end of the expert curriculum changes the mixture without a refit.
        return ("fits", len(fits), index, getattr(teacher, "in_stopped", False))
    if curriculum is not None and isinstance(index, int | np.integer):
        return ("in", index)
    if isinstance(step, int | np.integer):
        return ("step", step)
    state = teacher.curriculum_state()
    return ("state", state.fit_count, state.in_index, len(state.gaussians))


class Registry:
    """Every classroom and student of one service, backed by one :class:`Store`."""

    def __init__(
        self,
        store: Store,
        limits: Limits | None = None,
        refit_pool: RefitPool | None = None,
        lazy: bool = False,
    ) -> None:
        """``lazy``: load each stored student on its first use (or by :meth:`preload`)
        instead of all of them here, so that a restarted service answers at once."""
        self.store = store
        self.limits = limits or Limits()
        self.refit_pool = refit_pool
        self._lock = threading.Lock()
        self._classrooms: dict[str, ClassroomSpec] = {}
        self._students: dict[str, dict[str, _Student]] = {}
        self._unloaded: dict[tuple[str, str], StudentRow] = {}
        """Stored students not loaded yet (lazy mode), by (classroom id, student id)."""
        self._load_lock = threading.Lock()  # one student is restored at a time
        self._next_key = 1
        self._failed: str | None = None
        self._closed = False
        self._load(lazy)

    # -- start-up --------------------------------------------------------------------

    def _load(self, lazy: bool) -> None:
        with self.store.reading():
            classrooms = self.store.classrooms()
            rows = self.store.students()
            self._next_key = self.store.next_student_key()
        for classroom_id, spec in classrooms:
            self._classrooms[classroom_id] = ClassroomSpec(
                classroom_id,
                tuple(spec["names"]),
                tuple(spec["low"]),
                tuple(spec["high"]),
                (spec["reward_range"][0], spec["reward_range"][1]),
            )
            self._students[classroom_id] = {}
        self._unloaded = {(row.classroom_id, row.student_id): row for row in rows}
        if not lazy:
            self.preload()

    def preload(self, stop_on_error: bool = True) -> int:
        """Load every student not loaded yet (in the order they were added); how many.

        A lazy service runs this in a background thread; requests for a student it has
        not reached load that one first. A student whose log cannot be replayed raises
        :class:`StoreError` (with ``stop_on_error``) or is logged and skipped: it stays
        unusable, every request for it fails with that error, the others are served.
        """
        loaded = 0
        # list(...) copies atomically: requests pop entries while this runs.
        for row in sorted(list(self._unloaded.values()), key=lambda row: row.key):
            classroom_id, student_id = row.classroom_id, row.student_id
            if self._closed:
                break
            try:
                if self._load_student(classroom_id, student_id) is not None:
                    loaded += 1
            except Exception:
                if self._closed:
                    break  # the store closed under us: the service is stopping
                if stop_on_error:
                    raise
                log.exception("cannot load student %r of %r", student_id, classroom_id)
        return loaded

    def _unloaded_in(self, classroom_id: str) -> list[tuple[str, str]]:
        """The ids of a classroom's students not loaded yet (a copy: loads pop them)."""
        return [ids for ids in list(self._unloaded) if ids[0] == classroom_id]

    def _load_student(self, classroom_id: str, student_id: str) -> _Student | None:
        """Restore one stored student (if nobody did meanwhile); None if it is gone."""
        with self._load_lock:
            loaded = self._students.get(classroom_id, {}).get(student_id)
            if loaded is not None:
                return loaded
            row = self._unloaded.get((classroom_id, student_id))
            if row is None:
                return None
            with self.store.reading():
                student = self._restore(row)
            with self._lock:
                if self._unloaded.pop((classroom_id, student_id), None) is None:
                    return None  # its classroom was deleted meanwhile
                self._students[classroom_id][student_id] = student
            return student

    def _restore(self, row: StudentRow) -> _Student:
        classroom = self._classrooms[row.classroom_id]
        spec = TeacherSpec(row.spec["algorithm"], row.spec["seed"], row.spec["hyperparameters"])
        teacher = self._new_teacher(classroom, spec, row.prior)
        student = _Student(
            row.key,
            classroom,
            row.student_id,
            spec,
            row.spec.get("prior_origin", ""),
            teacher,
            self.limits.recent_kept,
            row.prior,
        )
        after = 0
        snapshot = self.store.snapshot(row.key)
        if snapshot is not None:
            after, blob = snapshot
            state = decode_state(blob)
            teacher.load_state_dict(state["teacher"])
            student.seq = after
            student.next_n = int(state["next_n"])
            student.version = int(state["version"])
            for n, task in zip(state["outstanding_n"], state["outstanding_tasks"], strict=True):
                student.outstanding[int(n)] = np.array(task, dtype=np.float64)
            student.marker = _marker(teacher)
        for event in self.store.events_after(row.key, after):
            if event.seq != student.seq + 1:
                raise StoreError(
                    f"event log of student {row.student_id!r} has a gap at {event.seq}"
                )
            if event.kind == ISSUE:
                task = teacher.sample_task()
                if event.task_n != student.next_n or not np.array_equal(task, event.task):
                    raise StoreError(
                        f"replay of student {row.student_id!r} diverged at event {event.seq}: "
                        "the teacher did not reproduce the logged task"
                    )
                student.next_n += 1
                student.outstanding[event.task_n] = task
                student.seq = event.seq
            elif event.kind == REPORT:
                if event.reward is None or event.task_n not in student.outstanding:
                    raise StoreError(
                        f"event log of student {row.student_id!r} reports task "
                        f"{event.task_n}, which is not outstanding at event {event.seq}"
                    )
                student.apply_report(event.task_n, event.reward, event.next_n)
            student.since_snapshot += 1
        last = self.store.last_reports(row.key, max(_ANSWERS_KEPT, self.limits.recent_kept))
        for event in last[-_ANSWERS_KEPT:]:
            if event.next_n is not None:
                student.remember_answer(event.task_n, event.next_n)
        for request_id, event in self.store.last_requests(row.key, _ANSWERS_KEPT):
            student.remember_request(
                request_id, IssuedTask(task_id(row.key, event.task_n), event.task)
            )
        student.recent.clear()
        for event in last[-self.limits.recent_kept :]:
            assert event.reward is not None
            student.recent.append((event.task, event.reward))
        return student

    # -- classrooms --------------------------------------------------------------------

    def create_classroom(self, spec: ClassroomSpec) -> ClassroomInfo:
        self._check_usable()
        check_id("classroom", spec.classroom_id)
        spec = _checked_classroom(spec, self.limits.max_dimensions)
        with self._lock:
            if spec.classroom_id in self._classrooms:
                raise AlreadyExistsError(f"classroom {spec.classroom_id!r} already exists")
            ticket = self.store.submit(
                [
                    Store.op_put_classroom(
                        spec.classroom_id,
                        {
                            "names": list(spec.names),
                            "low": list(spec.low),
                            "high": list(spec.high),
                            "reward_range": list(spec.reward_range),
                        },
                    )
                ]
            )
            self._wait(ticket)
            self._classrooms[spec.classroom_id] = spec
            self._students[spec.classroom_id] = {}
        return ClassroomInfo(spec)

    def get_classroom(self, classroom_id: str) -> ClassroomInfo:
        spec = self._classroom(classroom_id)
        for cid, sid in self._unloaded_in(classroom_id):
            self._load_student(cid, sid)
        students = list(self._students.get(classroom_id, {}).values())
        infos = []
        for student in students:
            with student.lock:
                infos.append(student.info())
        return ClassroomInfo(spec, tuple(infos))

    def list_classrooms(self) -> list[ClassroomInfo]:
        ids = sorted(self._classrooms)
        result = []
        for classroom_id in ids:
            try:
                result.append(self.get_classroom(classroom_id))
            except NotFoundError:  # deleted meanwhile
                continue
        return result

    def delete_classroom(self, classroom_id: str) -> None:
        self._check_usable()
        with self._lock:
            self._classroom(classroom_id)
            students = self._students.pop(classroom_id)
            del self._classrooms[classroom_id]
            for ids in self._unloaded_in(classroom_id):
                del self._unloaded[ids]
            for student in students.values():
                with student.lock:
                    student.deleted = True
                    self._notify_watchers(student, gone=True)
            self._wait(self.store.submit(Store.ops_delete_classroom(classroom_id)))

    # -- students ------------------------------------------------------------------------

    def add_student(
        self,
        classroom_id: str,
        student_id: str,
        spec: TeacherSpec,
        prior: dict[str, Any] | None = None,
        prior_from: str | None = None,
    ) -> StudentInfo:
        """Add a student; its prior is ``prior`` (uploaded) or ``prior_from``'s export."""
        self._check_usable()
        check_id("student", student_id)
        classroom = self._classroom(classroom_id)
        if isinstance(spec.seed, bool) or not isinstance(spec.seed, int) or spec.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {spec.seed!r}")
        if spec.seed >= 2**63:
            raise ValueError(f"seed must be below 2**63, got {spec.seed}")
        if prior is not None and prior_from is not None:
            raise ValueError("give either an uploaded prior or a student to take it from, not both")
        origin = ""
        if prior_from is not None:
            source = self._student(classroom_id, prior_from)
            with source.lock:
                try:
                    prior = source.teacher.export_prior()
                except ValueError as error:
                    raise FailedPreconditionError(
                        f"student {prior_from!r} has no prior to give: {error}"
                    ) from None
            if not prior["gmms"]:
                raise FailedPreconditionError(
                    f"student {prior_from!r} has fitted no GMM yet ({source.teacher.episodes} "
                    "episodes); its prior would be empty"
                )
            origin = f"student:{prior_from}"
        elif prior is not None:
            origin = "uploaded"
        if needs_prior(spec.algorithm) and prior is None:
            raise ValueError(
                f"teacher {spec.algorithm!r} needs a prior: take it from another student of "
                "the classroom (from_student) or upload one"
            )
        teacher = self._new_teacher(classroom, spec, prior)
        with self._lock:
            if classroom_id not in self._students:
                raise NotFoundError(f"classroom {classroom_id!r} was deleted")
            if (
                student_id in self._students[classroom_id]
                or (classroom_id, student_id) in self._unloaded
            ):
                raise AlreadyExistsError(
                    f"student {student_id!r} already exists in classroom {classroom_id!r}"
                )
            held = sum(len(s) for s in self._students.values()) + len(self._unloaded)
            if held >= self.limits.max_students:
                raise ResourceExhaustedError(
                    f"the service holds its maximum of {self.limits.max_students} students"
                )
            key = self._next_key
            row = StudentRow(
                key,
                classroom_id,
                student_id,
                {
                    "algorithm": spec.algorithm,
                    "seed": spec.seed,
                    "hyperparameters": spec.hyperparameters,
                    "prior_origin": origin,
                },
                prior,
            )
            self._wait(self.store.submit(Store.ops_put_student(row)))
            self._next_key += 1
            student = _Student(
                key,
                classroom,
                student_id,
                spec,
                origin,
                teacher,
                self.limits.recent_kept,
                prior,
            )
            self._students[classroom_id][student_id] = student
            with student.lock:
                return student.info()

    def get_student(self, classroom_id: str, student_id: str) -> StudentInfo:
        student = self._student(classroom_id, student_id)
        with student.lock:
            return student.info()

    # -- tasks and episodes ------------------------------------------------------------

    def sample_task(self, classroom_id: str, student_id: str, request_id: str = "") -> IssuedTask:
        task, ticket = self.sample_task_nowait(classroom_id, student_id, request_id=request_id)
        self._wait(ticket)
        return task

    def sample_task_nowait(
        self,
        classroom_id: str,
        student_id: str,
        blocking: bool = True,
        request_id: str = "",
        wake: bool = True,
    ) -> tuple[IssuedTask, Ticket]:
        """Issue a task; acknowledge it only once the returned ticket is committed.

        A ``request_id`` seen among the student's last 1,024 gets the task issued for it
        then (a retry), not a new one. With ``blocking=False``, raise :class:`Busy`
        rather than wait for the student. ``wake=False``: the caller commits the ticket
        itself (:meth:`Store.commit_pending`) instead of waking the committer thread.
        """
        self._check_usable()
        if request_id:
            check_id("request", request_id)
        student = self._student(classroom_id, student_id, load=blocking)
        with _locked(student, blocking):
            self._check_alive(student)
            earlier = student.requests.get(request_id) if request_id else None
            if earlier is not None:
                # Acknowledge once the original issue is durable (a barrier behind it).
                again = IssuedTask(earlier.task_id, earlier.values.copy())
                return again, self.store.submit([], wake)
            self._check_room(student)
            task, op = student.issue(request_id)
            ticket = self.store.submit([op], wake)
        return task, ticket

    def report_episode(
        self,
        classroom_id: str,
        student_id: str,
        task_id: str,
        reward: float,
        task: Sequence[float] | None = None,
        next_task: bool = False,
    ) -> ReportAck:
        """Apply one episode (once per task id) and optionally issue the next task."""
        ack, ticket = self.report_episode_nowait(
            classroom_id, student_id, task_id, reward, task, next_task
        )
        self._wait(ticket)
        return ack

    def report_episode_nowait(
        self,
        classroom_id: str,
        student_id: str,
        task_id: str,
        reward: float,
        task: Sequence[float] | None = None,
        next_task: bool = False,
        blocking: bool = True,
        wake: bool = True,
    ) -> tuple[ReportAck, Ticket]:
        """:meth:`report_episode` without waiting for the commit: acknowledge ``ack`` only
        once the returned ticket is committed (:meth:`check_committed`).

        With ``blocking=False``, raise :class:`Busy` (having changed nothing) rather than
        wait for the student's lock or run a slow step: a refit, or a snapshot.
        ``wake`` as for :meth:`sample_task_nowait`.
        """
        self._check_usable()
        student = self._student(classroom_id, student_id, load=blocking)
        n = self._task_number(student, task_id)
        if isinstance(reward, bool) or not isinstance(reward, int | float):
            raise ValueError(f"reward must be a number, got {type(reward).__name__}")
        if not math.isfinite(reward):
            raise ValueError(f"reward must be finite, got {reward} (for task {task_id})")
        with _locked(student, blocking):
            self._check_alive(student)
            if n not in student.outstanding:
                if n >= student.next_n:
                    raise NotFoundError(
                        f"task {task_id} was never issued to student {student_id!r}"
                    )
                # A retry of a report already applied: acknowledge once it is durable,
                # i.e. once a barrier queued behind the original write has committed.
                ticket = self.store.submit([], wake)
                answered = student.answers.get(n)
                nxt = None
                if next_task and answered is not None and answered in student.outstanding:
                    nxt = IssuedTask(
                        task_id_of(student, answered), student.outstanding[answered].copy()
                    )
                ack = ReportAck(True, student.teacher.episodes, False, nxt)
            else:
                if task is not None:
                    _check_same_task(student, task_id, student.outstanding[n], task)
                if next_task:
                    self._check_room(student, reporting=True)
                if not blocking and self._slow_report(student):
                    raise Busy(f"the next report of {student_id!r} refits or snapshots")
                answer = student.next_n if next_task else None
                changed, op = student.apply_report(n, float(reward), answer)
                ops = [op]
                nxt = None
                if answer is not None:
                    nxt, issue_op = student.issue()
                    ops.append(issue_op)
                    student.remember_answer(n, answer)
                student.since_snapshot += len(ops)
                if changed or self._snapshot_due(student):
                    ops.append(student.snapshot_op())
                ticket = self.store.submit(ops, wake)
                ack = ReportAck(False, student.teacher.episodes, changed, nxt)
                if changed:
                    self._notify_watchers(student)
        return ack, ticket

    def open_student(self, classroom_id: str, student_id: str) -> None:
        """Check that a student exists (the start of an episode stream); loads nothing."""
        self._check_usable()
        try:
            self._student(classroom_id, student_id, load=False)
        except Busy:
            pass  # stored, not loaded yet: its first report loads it

    # -- curriculum ----------------------------------------------------------------------

    def curriculum(
        self, classroom_id: str, student_id: str, recent_limit: int = 0
    ) -> CurriculumView:
        student = self._student(classroom_id, student_id)
        with student.lock:
            return self._view(student, recent_limit)

    def export_prior(self, classroom_id: str, student_id: str) -> dict[str, Any]:
        student = self._student(classroom_id, student_id)
        with student.lock:
            try:
                return student.teacher.export_prior()
            except ValueError as error:
                raise FailedPreconditionError(str(error)) from None

    def watch(
        self,
        classroom_id: str,
        student_id: str,
        recent_limit: int,
        deliver: Callable[[CurriculumView | None], None],
    ) -> tuple[CurriculumView, Callable[[], None]]:
        """The current curriculum, and ``deliver(view)`` on every later refit or advance.

        ``deliver`` runs in the thread that made the change, with the student's lock
        held: it must only hand the view over (e.g. ``call_soon_threadsafe``). It gets
        None when the student goes away (its classroom deleted, the service closing).
        Returns the view and a function that stops the deliveries.
        """
        student = self._student(classroom_id, student_id)
        token = object()
        with student.lock:
            self._check_alive(student)
            student.watchers[token] = (recent_limit, deliver)
            view = self._view(student, recent_limit)

        def cancel() -> None:
            with student.lock:
                student.watchers.pop(token, None)

        return view, cancel

    def _notify_watchers(self, student: _Student, gone: bool = False) -> None:
        """(Lock held.) Give every watcher of ``student`` its new view, or None if gone."""
        for recent_limit, deliver in list(student.watchers.values()):
            deliver(None if gone else self._view(student, recent_limit))
        if gone:
            student.watchers.clear()

    def _view(self, student: _Student, recent_limit: int) -> CurriculumView:
        limit = max(0, min(int(recent_limit), self.limits.recent_kept))
        recent = list(student.recent)[-limit:] if limit else []
        dim = student.classroom.dim
        return CurriculumView(
            student.classroom.classroom_id,
            student.student_id,
            student.teacher.curriculum_state(),
            np.array([t for t, _ in recent], dtype=np.float64).reshape(len(recent), dim),
            np.array([r for _, r in recent], dtype=np.float64),
            student.next_n,
            student.version,
        )

    # -- life cycle ----------------------------------------------------------------------

    @property
    def failed(self) -> str | None:
        """Why the registry stopped accepting writes (a store failure), or None."""
        return self._failed

    def close(self) -> None:
        """Refuse new work, wake watchers, commit what is queued and close the store."""
        self._closed = True
        for students in list(self._students.values()):
            for student in list(students.values()):
                with student.lock:
                    self._notify_watchers(student, gone=True)
        self.store.close()
        if self.refit_pool is not None:
            self.refit_pool.close()

    # -- helpers -------------------------------------------------------------------------

    def _classroom(self, classroom_id: str) -> ClassroomSpec:
        try:
            return self._classrooms[classroom_id]
        except (KeyError, TypeError):
            raise NotFoundError(f"no classroom {classroom_id!r}") from None

    def _student(self, classroom_id: str, student_id: str, load: bool = True) -> _Student:
        """The student; not loaded yet: load it now, or raise :class:`Busy` if not ``load``."""
        self._classroom(classroom_id)
        try:
            return self._students[classroom_id][student_id]
        except (KeyError, TypeError):
            pass
        if (classroom_id, student_id) in self._unloaded:
            if not load:
                raise Busy(f"student {student_id!r} is not loaded yet")
            student = self._load_student(classroom_id, student_id)
            if student is not None:
                return student
        raise NotFoundError(f"no student {student_id!r} in classroom {classroom_id!r}")

    def _task_number(self, student: _Student, task_id: str) -> int:
        match = _TASK_ID.match(task_id) if isinstance(task_id, str) else None
        if match is None:
            raise ValueError(f"malformed task id {task_id!r} (expected e.g. 't3.17')")
        if int(match.group(1)) != student.key:
            raise NotFoundError(
                f"task {task_id} was not issued to student {student.student_id!r} of "
                f"classroom {student.classroom.classroom_id!r}"
            )
        return int(match.group(2))

    def _check_room(self, student: _Student, reporting: bool = False) -> None:
        held = len(student.outstanding) - (1 if reporting else 0)
        if held >= self.limits.max_outstanding_tasks:
            raise ResourceExhaustedError(
                f"student {student.student_id!r} holds {held} tasks it has not reported "
                f"(the limit is {self.limits.max_outstanding_tasks}); report them first"
            )

    def _check_alive(self, student: _Student) -> None:
        if student.deleted:
            raise NotFoundError(f"classroom {student.classroom.classroom_id!r} was deleted")
        if self._closed:
            raise UnavailableError("the teacher service is shutting down")

    def _check_usable(self) -> None:
        if self._closed:
            raise UnavailableError("the teacher service is shutting down")
        if self._failed is not None:
            raise UnavailableError(f"the teacher service lost its store: {self._failed}")

    def _new_teacher(
        self, classroom: ClassroomSpec, spec: TeacherSpec, prior: dict[str, Any] | None
    ) -> Teacher:
        teacher = _build_teacher(classroom, spec, prior)
        if self.refit_pool is not None:
            teacher.use_fitter(self.refit_pool.fit)
        return teacher

    def _snapshot_due(self, student: _Student, coming: int = 0) -> bool:
        """Whether a snapshot is due once ``coming`` more events are logged."""
        return student.since_snapshot + coming >= self.limits.snapshot_every

    def _slow_report(self, student: _Student) -> bool:
        """Whether the next report of ``student`` (report + issue: two events) refits its
        GMM or writes a snapshot."""
        return self._snapshot_due(student, coming=2) or will_refit(student.teacher)

    def check_committed(self, ticket: Ticket) -> None:
        """After a ticket finished (callback): raise as :meth:`_wait` would if it failed."""
        try:
            ticket.raise_error()
        except StoreError as error:
            self._failed = str(error)  # memory is now ahead of the file
            raise

    def _wait(self, ticket: Ticket) -> None:
        try:
            ticket.wait(self.limits.commit_timeout_s)
        except StoreError as error:
            # Memory is now ahead of the file: stop acknowledging anything.
            self._failed = str(error)
            raise


class Busy(Exception):
    """A non-blocking call would have to wait (or run a slow step); nothing was changed."""


@contextmanager
def _locked(student: _Student, blocking: bool) -> Iterator[None]:
    if not student.lock.acquire(blocking):
        raise Busy(f"student {student.student_id!r} is busy")
    try:
        yield
    finally:
        student.lock.release()


def task_id_of(student: _Student, n: int) -> str:
    return task_id(student.key, n)


def _check_same_task(
    student: _Student, task_id: str, issued: np.ndarray, reported: Sequence[float]
) -> None:
    if list(reported) == issued.tolist():
        return  # the very task issued (inside the box): the common case, checked cheaply
    space = student.teacher.space
    checked = space.validate_task(reported)  # names wrong dimensions / out-of-box values
    if not np.allclose(checked, issued, rtol=1e-9, atol=1e-12):
        raise ValueError(
            f"task {task_id} was issued as {issued.tolist()}, but the report says it ran "
            f"{list(reported)}"
        )


def _checked_classroom(spec: ClassroomSpec, max_dimensions: int) -> ClassroomSpec:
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
        raise ValueError(f"task dimension names must be distinct, got {list(names)}")
    for name in names:
        if not name or len(name) > 128:
            raise ValueError(f"task dimension names need 1 to 128 characters, got {name!r}")
    return ClassroomSpec(
        spec.classroom_id,
        names,
        tuple(space.low.tolist()),
        tuple(space.high.tolist()),
        (reward_range.low, reward_range.high),
    )


def _build_teacher(
    classroom: ClassroomSpec, spec: TeacherSpec, prior: dict[str, Any] | None
) -> Teacher:
    try:
        return make_teacher(
            spec.algorithm,
            classroom.low,
            classroom.high,
            spec.seed,
            classroom.reward_range,
            prior=prior,
            **spec.hyperparameters,
        )
    except TypeError as error:  # e.g. a vector given for a number
        raise ValueError(f"invalid hyperparameters for {spec.algorithm!r}: {error}") from None
