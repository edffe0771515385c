"""The gRPC servicer: convert the request, call the registry, convert the answer back.

Two layers. :class:`TeacherServicer` holds the plain (blocking) method bodies; the
asyncio server runs them on a thread pool. :class:`EpisodeServicer` adds the hot paths
(``RunEpisodes``, ``ReportEpisode``, ``SampleTask``) and ``WatchCurriculum`` as
coroutines: a report is applied right on the event loop (tens of microseconds, no thread
hand-off) and its acknowledgement awaits the store's group commit, which (with
``sync="normal"``) also runs on the loop, once per loop iteration for every write of that
iteration; only a report that would block (its student busy, a refit or a snapshot due)
goes to the thread pool.

No status codes here: whatever the registry or a converter raises is mapped by
:func:`teacher_service.errors.status_for`, applied to every method in
:mod:`teacher_service.server`.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Executor
from functools import partial
from typing import Any, TypeVar

from teacher_service import convert
from teacher_service.api import teacher_pb2 as pb
from teacher_service.errors import UnavailableError
from teacher_service.models import CurriculumView, IssuedTask, ReportAck
from teacher_service.registry import Busy, Registry
from teacher_service.store import Ticket

__all__ = ["ASYNC_METHODS", "EpisodeServicer", "TeacherServicer", "in_thread"]

_WATCH_POLL_S = 0.5
"""How often an idle WatchCurriculum call checks whether the server is stopping."""

ASYNC_METHODS = ("RunEpisodes", "ReportEpisode", "SampleTask", "WatchCurriculum")
"""The methods :class:`EpisodeServicer` serves as coroutines; the rest run in threads."""

T = TypeVar("T")


class TeacherServicer:
    """The blocking method bodies, one per RPC (run on the server's thread pool)."""

    def __init__(self, registry: Registry) -> None:
        self.registry = registry

    # -- classrooms and students -----------------------------------------------------

    def CreateClassroom(self, request: pb.CreateClassroomRequest, context: Any) -> pb.Classroom:
        info = self.registry.create_classroom(convert.classroom_spec_from_proto(request))
        return convert.classroom_to_proto(info)

    def GetClassroom(self, request: pb.GetClassroomRequest, context: Any) -> pb.Classroom:
        return convert.classroom_to_proto(self.registry.get_classroom(request.classroom_id))

    def ListClassrooms(
        self, request: pb.ListClassroomsRequest, context: Any
    ) -> pb.ListClassroomsResponse:
        classrooms = self.registry.list_classrooms()
        return pb.ListClassroomsResponse(
            classrooms=[convert.classroom_to_proto(c) for c in classrooms]
        )

    def DeleteClassroom(
        self, request: pb.DeleteClassroomRequest, context: Any
    ) -> pb.DeleteClassroomResponse:
        self.registry.delete_classroom(request.classroom_id)
        return pb.DeleteClassroomResponse()

    def AddStudent(self, request: pb.AddStudentRequest, context: Any) -> pb.Student:
        if not request.HasField("teacher"):
            raise ValueError("AddStudent needs a teacher (algorithm and seed)")
        prior, prior_from = None, None
        source = request.prior.WhichOneof("source") if request.HasField("prior") else None
        if source == "from_student":
            prior_from = request.prior.from_student
        elif source == "uploaded":
            prior = convert.prior_from_proto(request.prior.uploaded)
        info = self.registry.add_student(
            request.classroom_id,
            request.student_id,
            convert.teacher_spec_from_proto(request.teacher),
            prior=prior,
            prior_from=prior_from,
        )
        return convert.student_to_proto(info)

    def GetStudent(self, request: pb.GetStudentRequest, context: Any) -> pb.Student:
        info = self.registry.get_student(request.classroom_id, request.student_id)
        return convert.student_to_proto(info)

    # -- curriculum --------------------------------------------------------------------

    def GetCurriculumState(
        self, request: pb.GetCurriculumStateRequest, context: Any
    ) -> pb.CurriculumState:
        view = self.registry.curriculum(
            request.classroom_id, request.student_id, request.recent_limit
        )
        return convert.curriculum_to_proto(view)

    def ExportPrior(self, request: pb.ExportPriorRequest, context: Any) -> pb.Prior:
        prior = self.registry.export_prior(request.classroom_id, request.student_id)
        return convert.prior_to_proto(prior)


class EpisodeServicer:
    """The coroutine methods of the asyncio server (see the module docstring)."""

    def __init__(
        self,
        registry: Registry,
        slow_steps: Executor,
        calls: Executor,
        stopping: threading.Event,
    ) -> None:
        """``slow_steps`` runs the reports that refit or snapshot (they wait on the refit
        workers); ``calls`` runs the short blocking calls, so that those never queue
        behind refits."""
        self.registry = registry
        self.slow_steps = slow_steps
        self.calls = calls
        self.stopping = stopping
        self._wakeups = _Wakeups()
        self._idle_streams: set[asyncio.Task[Any]] = set()
        self.commit_on_loop = registry.store.sync == "normal"
        """Commit the loop's writes on the loop itself, once per loop iteration (see
        :meth:`committed`); with ``sync="full"`` (an fsync per commit) the committer
        thread does it, so that the loop never waits for the disk."""
        self._flush_due = False

    async def committed(self, ticket: Ticket) -> None:
        """Wait (without blocking the loop) until ``ticket``'s write is committed.

        With :attr:`commit_on_loop`, the first write of a loop iteration schedules one
        group commit at the end of that iteration (after every report that arrived with
        it was applied): a write to SQLite's WAL, tens of microseconds, and no hand-off
        to the committer thread and back (two thread wake-ups per report). If another
        thread commits at that moment, it takes these writes too, or leaves them to the
        committer thread.
        """
        if not ticket.done:
            loop = asyncio.get_running_loop()
            done = loop.create_future()
            ticket.add_done_callback(partial(self._wakeups.add, done))
            if self.commit_on_loop and not self._flush_due:
                self._flush_due = True
                loop.call_soon(self._flush)
            # No timeout here (a timer per report costs more than the report): a commit
            # that fails finishes its ticket with the error, and the client's deadline
            # bounds the rest.
            await done
        self.registry.check_committed(ticket)

    def _flush(self) -> None:
        self._flush_due = False
        self.registry.store.commit_pending()

    async def sample(self, classroom_id: str, student_id: str, request_id: str = "") -> IssuedTask:
        args = (classroom_id, student_id)
        wake = not self.commit_on_loop
        try:
            task, ticket = self.registry.sample_task_nowait(*args, False, request_id, wake)
        except Busy:
            sample = self.registry.sample_task
            return await in_thread(self.slow_steps, sample, *args, request_id)
        await self.committed(ticket)
        return task

    async def report(
        self,
        classroom_id: str,
        student_id: str,
        task_id: str,
        reward: float,
        task: list[float] | None,
        next_task: bool,
    ) -> ReportAck:
        """``registry.report_episode(...)``: inline if it cannot block, else in a thread."""
        args = (classroom_id, student_id, task_id, reward, task, next_task)
        try:
            ack, ticket = self.registry.report_episode_nowait(
                *args, blocking=False, wake=not self.commit_on_loop
            )
        except Busy:
            return await in_thread(self.slow_steps, self.registry.report_episode, *args)
        await self.committed(ticket)
        return ack

    # -- the RPCs ------------------------------------------------------------------------

    async def SampleTask(self, request: pb.SampleTaskRequest, context: Any) -> pb.Task:
        task = await self.sample(request.classroom_id, request.student_id, request.request_id)
        return convert.task_to_proto(task)

    async def ReportEpisode(
        self, request: pb.ReportEpisodeRequest, context: Any
    ) -> pb.ReportEpisodeResponse:
        if not request.HasField("result"):
            raise ValueError("ReportEpisode needs a result (task_id and reward)")
        result = request.result
        ack = await self.report(
            request.classroom_id,
            request.student_id,
            result.task_id,
            result.reward,
            list(result.task) or None,
            request.next_task,
        )
        response = pb.ReportEpisodeResponse(
            duplicate=ack.duplicate,
            episodes=ack.episodes,
            curriculum_changed=ack.curriculum_changed,
        )
        if ack.next is not None:
            response.next.CopyFrom(convert.task_to_proto(ack.next))
        return response

    async def RunEpisodes(
        self, requests: AsyncIterator[pb.RunEpisodesRequest], context: Any
    ) -> AsyncIterator[pb.RunEpisodesResponse]:
        first = await anext(requests, None)
        if first is None:
            return
        if first.WhichOneof("kind") != "open":
            raise ValueError("the first message of RunEpisodes must be 'open' (which student)")
        classroom_id, student_id = first.open.classroom_id, first.open.student_id
        self.registry.open_student(classroom_id, student_id)
        if first.open.first_task:
            task = await self.sample(classroom_id, student_id)
            yield pb.RunEpisodesResponse(task=convert.task_to_proto(task))
        else:
            yield pb.RunEpisodesResponse()
        while (request := await self._next_request(requests)) is not None:
            if request.WhichOneof("kind") != "result":
                raise ValueError("RunEpisodes takes one 'open' message, then only results")
            result = request.result
            ack = await self.report(
                classroom_id,
                student_id,
                result.task_id,
                result.reward,
                list(result.task) or None,
                True,
            )
            # A duplicate whose answer is no longer outstanding still gets a task to run.
            nxt = ack.next or await self.sample(classroom_id, student_id)
            yield pb.RunEpisodesResponse(
                task=convert.task_to_proto(nxt),
                duplicate=ack.duplicate,
                episodes=ack.episodes,
                curriculum_changed=ack.curriculum_changed,
            )

    async def _next_request(
        self, requests: AsyncIterator[pb.RunEpisodesRequest]
    ) -> pb.RunEpisodesRequest | None:
        """The stream's next message; on shutdown, UNAVAILABLE instead of waiting for it.

        An episode stream is idle between a student's reports (a whole episode, often
        seconds), so a draining server would otherwise wait out its whole grace period.
        Every answered report is already committed; the client re-opens the stream to the
        restarted server (:class:`teacher_service.client.EpisodeStream` does).
        """
        task = asyncio.current_task()
        assert task is not None
        if self.stopping.is_set():
            raise UnavailableError("the teacher service is shutting down")
        self._idle_streams.add(task)
        try:
            return await anext(requests, None)
        except asyncio.CancelledError:
            if not self.stopping.is_set():
                raise  # the client went away
            task.uncancel()
            raise UnavailableError("the teacher service is shutting down") from None
        finally:
            self._idle_streams.discard(task)

    def end_idle_streams(self) -> None:
        """(On the loop.) Wake every stream waiting for its client; they end UNAVAILABLE."""
        for task in list(self._idle_streams):
            task.cancel()

    async def WatchCurriculum(
        self, request: pb.WatchCurriculumRequest, context: Any
    ) -> AsyncIterator[pb.CurriculumState]:
        cid, sid = request.classroom_id, request.student_id
        loop = asyncio.get_running_loop()
        changes: asyncio.Queue[CurriculumView | None] = asyncio.Queue()

        def deliver(view: CurriculumView | None) -> None:  # in the changing thread
            try:
                loop.call_soon_threadsafe(changes.put_nowait, view)
            except RuntimeError:  # the loop is closed: the server has stopped
                pass

        # In a thread: watch() takes the student's lock, which a refit may hold a while.
        view, cancel = await in_thread(
            self.calls, self.registry.watch, cid, sid, request.recent_limit, deliver
        )
        try:
            yield convert.curriculum_to_proto(view)
            while not self.stopping.is_set():
                try:
                    changed = await asyncio.wait_for(changes.get(), _WATCH_POLL_S)
                except TimeoutError:
                    continue
                if changed is None:  # deleted, or the service closes: say which
                    self.registry.open_student(cid, sid)
                    return
                yield convert.curriculum_to_proto(changed)
        finally:
            cancel()


async def in_thread(executor: Executor, function: Callable[..., T], *args: Any) -> T:
    """``function(*args)`` run on ``executor``, awaited without blocking the loop."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(executor, partial(function, *args))


class _Wakeups:
    """Resolve futures of the event loop from the committing thread, one wake-up per batch.

    (A commit that ran on the loop itself resolves its futures at once.)

    A group commit finishes many tickets at once; instead of one ``call_soon_threadsafe``
    (a self-pipe write and a loop wake-up) per ticket, the first ticket of a batch
    schedules one drain that resolves every future queued by then.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ready: list[asyncio.Future[None]] = []

    def add(self, done: asyncio.Future[None]) -> None:
        if asyncio.events._get_running_loop() is done.get_loop():
            # Committed on the loop itself (commit_on_loop): resolve it right here.
            if not done.done():
                done.set_result(None)
            return
        with self._lock:
            self._ready.append(done)
            if len(self._ready) > 1:
                return  # a drain is already scheduled
        try:
            done.get_loop().call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed: the server has stopped
            pass

    def _drain(self) -> None:
        with self._lock:
            ready, self._ready = self._ready, []
        for done in ready:
            if not done.done():  # the call may have been cancelled meanwhile
                done.set_result(None)
