"""The hot path: issue tasks and apply reports, following :mod:`.durability`'s protocol.

Everything here runs on the registry's event loop, inside the student's turn; a report
that refits (:meth:`Teacher.next_update_refits`) or writes a snapshot does that step on
a thread (the refit itself may then run in a refit worker process, see
:mod:`teacher_service.registry.offload`), the turn still held, so the student's other requests
wait for it and every other student is served meanwhile.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import replace
from typing import Any, TypeVar

import numpy as np

from teacher_service.errors import FailedPreconditionError, NotFoundError, UnavailableError
from teacher_service.models import (
    EpisodeReport,
    IssuedTask,
    ReportAck,
    ValueAnswer,
    ValueRequest,
)
from teacher_service.registry.durability import Durability, to_the_end
from teacher_service.registry.limits import Limits
from teacher_service.registry.store import Op, Store
from teacher_service.registry.student import Student
from teacher_service.registry.validation import check_reward, check_same_task, task_number
from teacher_service.registry.values import (
    check_value_request_fits,
    checked_values,
    value_request_id,
)
from teacher_service.teachers import encode_state
from teacher_service.teachers.base import EpisodeData

__all__ = ["Episodes"]

T = TypeVar("T")


class Episodes:
    """Issue and report, for students the registry has looked up."""

    def __init__(self, durability: Durability, limits: Limits, blocking: Executor) -> None:
        """``blocking`` runs the steps that must leave the loop (refits, snapshots)."""
        self.durability = durability
        self.limits = limits
        self.blocking = blocking

    async def sample_task(self, student: Student, request_id: str = "") -> IssuedTask:
        """Issue a task, acknowledged once its issue is committed.

        A ``request_id`` seen among the student's last 1,024 gets the task issued for it
        then (a retry), not a new one. A student holding ``max_outstanding_tasks`` has its
        oldest outstanding task expire to make room (:meth:`Student.issue`).
        """
        async with student.turn:
            self.check_alive(student)
            earlier = student.requests.get(request_id) if request_id else None
            if earlier is not None:
                # Acknowledge once the original issue is durable (it is in the latest
                # write or before it).
                task = IssuedTask(earlier.task_id, earlier.values.copy())
                write = student.last_write
            else:
                task, op = await self._issue(student, request_id)
                write = self._queue(student, [op])
        if write is not None:
            await self.durability.committed(write)
        return task

    async def report_episode(
        self,
        student: Student,
        task_id: str,
        reward: float,
        task: Sequence[float] | None = None,
        next_task: bool = False,
        episode: EpisodeData | None = None,
        answer: ValueAnswer | None = None,
    ) -> ReportAck:
        """Apply one episode (once per task id) and optionally issue the next task.

        ``episode`` (steps, initial observation) is read only for a teacher that
        ``needs_values``, its ``success`` only by one that ``reads_success`` (logged
        with the report where given). When the report of a teacher that needs values
        reaches an update point, the report is not applied: the ack carries a
        :class:`ValueRequest` (nothing is written), and the same report sent again with
        the matching ``answer`` is applied with those values, logged with the report
        (see the proto's ValueRequest).
        """
        report = EpisodeReport(task_id, reward, task, episode, answer)
        (ack,) = await self.report_episodes(student, [report], next_task)
        return ack

    async def report_episodes(
        self,
        student: Student,
        reports: Sequence[EpisodeReport],
        next_task: bool = False,
        reissue: bool = False,
    ) -> list[ReportAck]:
        """Apply several episodes of one student in their order, exactly as one
        :meth:`report_episode` each, in one turn and one durable write: the acks, one per
        report applied (or acknowledged as a duplicate), in order.

        A report that needs value estimates first ends the list: if reports came before
        it, their acks are returned (send the rest again); if it is the first, its ack
        alone, carrying the :class:`ValueRequest` (nothing applied). Ids and rewards are
        checked before anything is applied; a report refused later (a task never issued,
        or expired) raises once the reports before it are durable, which are applied.
        ``reissue`` (an episode stream, where every report gets a task to run): a
        duplicate whose next task is no longer outstanding gets a new one, issued in its
        place in the order of the reports.
        """
        key, classroom_id = student.key, student.classroom.classroom_id
        checked = [
            (
                task_number(r.task_id, key, student.student_id, classroom_id),
                check_reward(r.reward, r.task_id),
            )
            for r in reports
        ]
        acks: list[ReportAck] = []
        ops: list[Op] = []
        refused: Exception | None = None
        async with student.turn:
            self.check_alive(student)
            try:
                for report, (n, reward) in zip(reports, checked, strict=True):
                    ack = await self._report(student, report, n, reward, next_task, ops, reissue)
                    if ack.value_request is not None:
                        # Alone, as for a single report: the acks so far go first, and the
                        # rest is sent again (it first, with its values).
                        if not acks:
                            acks.append(ack)
                        break
                    acks.append(ack)
            except Exception as error:
                refused = error
            finally:
                # What was applied is logged, even when a later report is refused.
                write = self._queue(student, ops) if ops else student.last_write
        if write is not None:
            await self.durability.committed(write)
        if refused is not None:
            raise refused
        return acks

    async def _report(
        self,
        student: Student,
        report: EpisodeReport,
        n: int,
        reward: float,
        next_task: bool,
        ops: list[Op],
        reissue: bool,
    ) -> ReportAck:
        """(Turn held.) Apply one checked report, adding the events to log to ``ops``."""
        task_id = report.task_id
        if n not in student.outstanding:
            if n >= student.next_n:
                raise NotFoundError(
                    f"task {task_id} was never issued to student {student.student_id!r}"
                )
            if n in student.expired:
                raise FailedPreconditionError(
                    f"task {task_id} expired unreported: student "
                    f"{student.student_id!r} reached its limit of "
                    f"{student.max_outstanding} outstanding tasks, and the "
                    "oldest expires when another is issued; sample a new task"
                )
            # A retry of a report already applied: acknowledged once the original is
            # durable (the caller waits for the latest write, which comes after it), with
            # the task issued in the same step if still outstanding.
            answered = student.answers.get(n)
            nxt = None
            if next_task and answered is not None and answered in student.outstanding:
                values = student.outstanding[answered].copy()
                nxt = IssuedTask(student.task_id_of(answered), values)
            elif next_task and reissue:
                # Its next task has been reported (or expired) since: a new one, issued
                # here, in order, as a stream answering this message alone would.
                nxt, issue_op = await self._issue(student)
                ops.append(issue_op)
            return ReportAck(True, student.teacher.episodes, False, nxt)
        if report.task is not None:
            issued = student.outstanding[n]
            check_same_task(student.teacher.space, task_id, issued, report.task)
        data = None
        episode = report.episode
        if student.teacher.needs_values:
            data, wanted = self._values(student, task_id, episode, report.answer)
            if wanted is not None:  # nothing applied, nothing to wait for
                return ReportAck(False, student.teacher.episodes, False, None, wanted)
        elif student.teacher.reads_success and episode is not None:
            # Only the trainer's success matters to it (logged with the report).
            if episode.success is not None:
                data = EpisodeData(success=episode.success)
        return await self._apply(student, n, reward, next_task, data, ops)

    def _values(
        self,
        student: Student,
        task_id: str,
        episode: EpisodeData | None,
        answer: ValueAnswer | None,
    ) -> tuple[EpisodeData, ValueRequest | None]:
        """(Turn held; a teacher that ``needs_values``.) The report's episode data with
        the values it needs, or the request for them when ``answer`` does not give them."""
        episode = episode if episode is not None else EpisodeData()
        if episode.initial_observation is not None:
            size = np.asarray(episode.initial_observation).size
            check_value_request_fits(
                size, student.teacher.most_values(), self.limits.max_message_bytes
            )
        wanted = student.teacher.value_request(episode)  # ValueError for bad episode data
        if wanted is None:
            return replace(episode, values=None), None
        request_id = value_request_id(task_id, wanted)
        if answer is None or answer.request_id != request_id:
            return episode, ValueRequest(request_id, wanted)
        return replace(episode, values=checked_values(answer.values, len(wanted))), None

    async def _apply(
        self,
        student: Student,
        n: int,
        reward: float,
        next_task: bool,
        episode: EpisodeData | None,
        ops: list[Op],
    ) -> ReportAck:
        """(Turn held.) Apply the report of task ``n``; the ack. Each event to log joins
        ``ops`` as soon as memory has changed, so that a later step that fails (the next
        task's draw, a snapshot's encoding) cannot leave memory ahead of the log: the
        caller queues ``ops`` whatever happens."""
        answer = student.next_n if next_task else None
        if student.teacher.next_update_refits():
            changed, op = await self._off_loop(student.apply_report, n, reward, answer, episode)
        else:
            changed, op = student.apply_report(n, reward, answer, episode)
        at = len(ops)
        ops.append(op)
        if episode is not None:
            ops.append(student.report_data_op(episode))
        nxt = None
        if answer is not None:
            try:
                nxt, issue_op = await self._issue(student)
            except BaseException:
                ops[at] = Store.without_next_task(op)  # no task was issued with it
                raise
            # One event row for the report and its next task (the episode data's row,
            # keyed by the report's seq, may sit between them: rows are keyed, not ordered).
            ops[at : at + 1] = Store.ops_report_and_issue(op, issue_op)
            student.answers.remember(n, answer)
        snapshot_now = changed and student.teacher.snapshot_on_change
        if snapshot_now or student.since_snapshot >= self.limits.snapshot_every:
            state = student.snapshot_state()
            blob = await self._off_loop(encode_state, state)
            ops.append(Store.op_snapshot(student.key, student.seq, blob))
        if changed:
            kept = self.limits.recent_kept
            student.watchers.notify(lambda limit: student.view(limit, kept))
        if student.watchers.listening:  # a dashboard page shows this student
            student.watchers.reported()
        return ReportAck(False, student.teacher.episodes, changed, nxt)

    async def _issue(self, student: Student, request_id: str = "") -> tuple[IssuedTask, Op]:
        """(Turn held.) :meth:`Student.issue`, off the loop when the draw first trains the
        teacher's networks (GoalGAN's pretraining: seconds of work)."""
        if student.teacher.next_sample_trains():
            return await self._off_loop(student.issue, request_id)
        return student.issue(request_id)

    async def _off_loop(self, function: Callable[..., T], *args: Any) -> T:
        """``function(*args)`` on the blocking executor, awaited to its end.

        It is one step of a change to a student (a refit inside ``update``, encoding the
        snapshot that follows it): should the call be cancelled meanwhile (its client
        gone), the change must still be completed and logged, or memory would be ahead
        of the event log. So the cancellation is absorbed: the request finishes, and its
        answer goes nowhere.
        """
        future = asyncio.get_running_loop().run_in_executor(self.blocking, function, *args)
        return await to_the_end(future)

    def _queue(self, student: Student, ops: list[Op]) -> asyncio.Future[None]:
        write = self.durability.queue(ops)
        student.last_write = write
        return write

    def check_alive(self, student: Student) -> None:
        if student.deleted:
            raise NotFoundError(f"classroom {student.classroom.classroom_id!r} was deleted")
        if self.durability.closing:
            raise UnavailableError("the teacher service is shutting down")
