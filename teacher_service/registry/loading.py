"""Lazy loading: a stored student comes back on its first use, from snapshot + log.

A restarted service answers at once: it knows every stored student's row, and restores
each one (its latest snapshot, then the events logged after it, replayed through the
teacher) when a request first needs it, or when the background :meth:`Loader.preload`
reaches it. Restores read the store and replay up to ``snapshot_every`` events, so they
run on a thread of their own, one student at a time (the store's read connection is
single-threaded), never on the event loop.

A student whose stored state cannot be read back (a log that does not replay, a snapshot
that does not decode, an unreadable spec or prior) stays alone: it is marked unavailable
with the reason (logged once, one line), listed as such, and each of its own requests
answers :class:`DataLossError` with that reason, without trying again; the other students
are served. Its rows are left as they are, for a person to repair (or to delete with its
classroom); the next start tries again.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from teacher_service.errors import DataLossError, StoreError, UnavailableError
from teacher_service.models import (
    Assessment,
    AssessmentPlan,
    ClassroomSpec,
    IssuedTask,
    StudentInfo,
    TeacherSpec,
)
from teacher_service.registry.limits import ANSWERS_KEPT, Limits
from teacher_service.registry.store import (
    ASSESS,
    ASSESSMENT_KINDS,
    ISSUE,
    REPORT,
    REPORT_ISSUE,
    EventRow,
    Store,
    StudentRow,
)
from teacher_service.registry.student import Student, new_teacher
from teacher_service.teachers import decode_state
from teacher_service.teachers.base import EpisodeData
from teacher_service.teachers.gmm_fit import Fitter
from teacher_service.threads import name_os_thread

__all__ = ["Loader", "restore"]

log = logging.getLogger("teacher_service")

Ids = tuple[str, str]
"""(classroom id, student id)."""


def restore(
    store: Store,
    row: StudentRow,
    classroom: ClassroomSpec,
    limits: Limits,
    fitter: Fitter | None = None,
) -> Student:
    """Rebuild a stored student exactly as it was after its last logged event.

    Blocking (reads the store, replays the log): call it off the event loop. Raises
    :class:`StoreError` when the row is damaged, the log has a gap or the replay does
    not reproduce it (and whatever a damaged snapshot or event makes the teacher raise).
    """
    if row.damaged:
        raise StoreError(row.damaged)
    spec = TeacherSpec(row.spec["algorithm"], row.spec["seed"], row.spec["hyperparameters"])
    teacher = new_teacher(classroom, spec, row.prior, fitter)
    student = Student(
        row.key,
        classroom,
        row.student_id,
        spec,
        row.spec.get("prior_origin", ""),
        teacher,
        limits.recent_kept,
        row.prior,
    )
    student.max_outstanding = limits.max_outstanding_tasks
    if "assessments" in row.spec:
        student.plan = AssessmentPlan.from_stored(row.spec["assessments"])
    after = 0
    snapshot = store.snapshot(row.key)
    if snapshot is not None:
        after, blob = snapshot
        try:
            state = decode_state(blob)
        except ValueError as error:
            raise StoreError(f"its snapshot at event {after} cannot be decoded: {error}") from None
        student.load_snapshot(after, state)
        # The snapshot's teacher has applied these; the student's record needs them too.
        for event in store.assessments(row.key, after):
            assessment = _assessment(event)
            student.assessments[assessment.kind] = assessment
    # A teacher that learns from value estimates applies each report with its episode
    # data and the values it was answered with, as logged; one that learns from a
    # binary success, with the success its trainer gave (where it gave one).
    reads_data = teacher.needs_values or teacher.reads_success
    data = store.report_data_after(row.key, after) if reads_data else {}
    for event in store.events_after(row.key, after):
        # A report-and-issue row stands for two events: the report's seq is one less.
        first_seq = event.seq - 1 if event.kind == REPORT_ISSUE else event.seq
        if first_seq != student.seq + 1:
            raise StoreError(f"event log of student {row.student_id!r} has a gap at {event.seq}")
        if event.kind == ISSUE:
            _replay_issue(student, row, event.seq, event.task_n, event.task, event.next_n)
        elif event.kind in (REPORT, REPORT_ISSUE):
            if event.reward is None or event.task_n not in student.outstanding:
                raise StoreError(
                    f"event log of student {row.student_id!r} reports task "
                    f"{event.task_n}, which is not outstanding at event {first_seq}"
                )
            logged = data.get(first_seq)
            if logged is None and teacher.needs_values:
                raise StoreError(
                    f"report event {first_seq} of student {row.student_id!r} has no "
                    "episode data (steps, initial observation), which its teacher needs"
                )
            episode = None if logged is None else EpisodeData(*logged)
            student.apply_report(event.task_n, event.reward, event.next_n, episode)
            if event.kind == REPORT_ISSUE:
                assert event.next_n is not None and event.issued is not None
                _replay_issue(student, row, event.seq, event.next_n, event.issued, None)
        elif event.kind == ASSESS:
            student.take_assessment(_assessment(event))
    # The retry caches and the recent episodes come from the log's latest events.
    last = store.last_reports(row.key, max(ANSWERS_KEPT, limits.recent_kept))
    for event in last[-ANSWERS_KEPT:]:
        if event.next_n is not None:
            student.answers.remember(event.task_n, event.next_n)
    for request_id, event in store.last_requests(row.key, ANSWERS_KEPT):
        student.requests.remember(
            request_id, IssuedTask(student.task_id_of(event.task_n), event.task)
        )
    student.recent.clear()
    for event in last[-limits.recent_kept :]:
        assert event.reward is not None
        student.recent.append((event.task, event.reward))
    return student


def _assessment(event: EventRow) -> Assessment:
    code = event.next_n or 0
    if not 1 <= code <= len(ASSESSMENT_KINDS):
        raise StoreError(f"assessment event {event.seq} has an unknown kind {code}")
    return Assessment(ASSESSMENT_KINDS[code - 1], event.task_n, event.task)


def _replay_issue(
    student: Student,
    row: StudentRow,
    seq: int,
    task_n: int,
    logged: np.ndarray,
    expired_through: int | None,
) -> None:
    """Re-issue logged task ``task_n`` (event ``seq``), which the teacher must draw again:
    bit for bit on the CPU that wrote the log, up to the last bits on another."""
    if task_n != student.next_n:
        raise _diverged(row, seq)
    task = student.replay_issue(task_n, logged, expired_through)
    if not student.teacher.space.same_task_up_to_rounding(task, logged):
        raise _diverged(row, seq)


def _diverged(row: StudentRow, seq: int) -> StoreError:
    return StoreError(
        f"replay of student {row.student_id!r} diverged at event {seq}: "
        "the teacher did not reproduce the logged task"
    )


class Loader:
    """The stored students not loaded yet, and the loads in flight. On the event loop."""

    def __init__(
        self,
        store: Store,
        rows: list[StudentRow],
        restore_row: Callable[[StudentRow], Student],
        install: Callable[[Student], None],
    ) -> None:
        """``restore_row(row)`` builds a student (off the loop); ``install(student)``
        makes it live (on the loop)."""
        self._restore_row = restore_row
        self._install = install
        self.unloaded: dict[Ids, StudentRow] = {(r.classroom_id, r.student_id): r for r in rows}
        self.failures: dict[Ids, str] = {}
        """Why a student cannot be loaded: it stays stored (and in ``unloaded``), is
        listed as unavailable, and every request for it fails with
        :class:`DataLossError` and this reason; the other students are served."""
        self._loading: dict[Ids, asyncio.Future[Student | None]] = {}
        self._thread = ThreadPoolExecutor(
            1, thread_name_prefix="teacher-load", initializer=name_os_thread
        )
        self.closed = False

    def __contains__(self, ids: Ids) -> bool:
        return ids in self.unloaded

    def in_classroom(self, classroom_id: str) -> list[Ids]:
        return [ids for ids in self.unloaded if ids[0] == classroom_id]

    def forget_classroom(self, classroom_id: str) -> None:
        """Its classroom was deleted: these students will never load."""
        for ids in self.in_classroom(classroom_id):
            del self.unloaded[ids]
            self.failures.pop(ids, None)

    async def load(self, ids: Ids) -> Student | None:
        """Restore (and install) one stored student; None if it is gone meanwhile.

        Concurrent requests for the same student share one restore, which runs as a
        task of its own: a caller that goes away does not cancel it for the others.
        Raises :class:`DataLossError` for a student whose stored state cannot be read
        back (tried once; later calls answer the same reason at once).
        """
        failure = self.failures.get(ids)
        if failure is not None and ids in self.unloaded:
            raise DataLossError(failure)
        pending = self._loading.get(ids)
        if pending is None:
            row = self.unloaded.get(ids)
            if row is None:
                return None
            pending = asyncio.ensure_future(self._load(ids, row))
            self._loading[ids] = pending
        return await asyncio.shield(pending)

    async def _load(self, ids: Ids, row: StudentRow) -> Student | None:
        loop = asyncio.get_running_loop()
        try:
            student = await loop.run_in_executor(self._thread, self._restore_row, row)
        except Exception as error:
            if self.closed:  # the store closed under us: the service is stopping
                raise UnavailableError("the teacher service is stopping") from None
            cause = (
                str(error) if isinstance(error, StoreError) else f"{type(error).__name__}: {error}"
            )
            reason = (
                f"student {row.student_id!r} of classroom {row.classroom_id!r} cannot be "
                f"restored from the store: {cause}"
            )
            self.failures[ids] = reason
            log.error("%s; it is unavailable, its stored rows are left as they are", reason)
            raise DataLossError(reason) from None
        finally:
            del self._loading[ids]
        if self.unloaded.pop(ids, None) is None:
            return None  # its classroom was deleted meanwhile
        self.failures.pop(ids, None)
        self._install(student)
        return student

    async def preload(self, stop_on_error: bool = True) -> int:
        """Load every student not loaded yet (in the order they were added); how many.

        A student whose stored state cannot be read back raises :class:`DataLossError`
        (with ``stop_on_error``) or is marked unavailable (logged once) and skipped.
        """
        loaded = 0
        for row in sorted(self.unloaded.values(), key=lambda row: row.key):
            if self.closed:
                break
            try:
                if await self.load((row.classroom_id, row.student_id)) is not None:
                    loaded += 1
            except Exception:
                if self.closed:
                    break  # the store closed under us: the service is stopping
                if stop_on_error:
                    raise
                # A DataLossError was logged (once) where it was found.
        return loaded

    def unavailable(self, classroom_id: str) -> list[tuple[int, StudentInfo]]:
        """(student key, info) of each student of the classroom marked unavailable."""
        result = []
        for ids in self.in_classroom(classroom_id):
            info = self.unavailable_info(ids)
            if info is not None:
                result.append((self.unloaded[ids].key, info))
        return result

    def unavailable_info(self, ids: Ids) -> StudentInfo | None:
        """The info of a student marked unavailable (with the reason), else None."""
        reason = self.failures.get(ids)
        row = self.unloaded.get(ids)
        return None if reason is None or row is None else _unavailable_info(row, reason)

    def close(self) -> None:
        """Stop loading (blocks until the restore running now, if any, is done)."""
        self.closed = True
        self._thread.shutdown(wait=True, cancel_futures=True)


def _unavailable_info(row: StudentRow, reason: str) -> StudentInfo:
    """What can be told of a student that cannot be restored: its ids, what is readable
    of its teacher spec, no counts, and why."""
    spec = row.spec
    algorithm = spec.get("algorithm")
    seed = spec.get("seed")
    hyper = spec.get("hyperparameters")
    origin = spec.get("prior_origin")
    teacher = TeacherSpec(
        algorithm if isinstance(algorithm, str) else "",
        seed if isinstance(seed, int) and not isinstance(seed, bool) else 0,
        dict(hyper) if isinstance(hyper, dict) else {},
    )
    return StudentInfo(
        row.classroom_id,
        row.student_id,
        teacher,
        0,
        0,
        0,
        origin if isinstance(origin, str) else "",
        reason,
    )
