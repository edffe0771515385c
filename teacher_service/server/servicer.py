"""The gRPC servicer: convert the request, await the registry, convert the answer back.

Every method is a coroutine of the server's event loop, which also owns the registry
(:mod:`teacher_service.registry`): a report is applied right on the loop (tens of
microseconds, no thread hand-off) and answered once the store's writer thread has
committed it; the few blocking steps (refits, snapshots, student restores) are sent off
the loop by the registry itself.

No status codes here: whatever the registry or a converter raises is mapped by
:func:`teacher_service.errors.status_for`, applied to every method in
:mod:`teacher_service.server.app`.

Streams are the calls that can stay open for as long as a client likes, so the servicer
bounds them itself: at most ``max_streams`` RunEpisodes and WatchCurriculum calls at once
(one more is refused with RESOURCE_EXHAUSTED), and a RunEpisodes call must send its
``open`` within ``open_timeout_s``. Unary calls and health are not counted: they end on
their own, and health must answer however many streams are open.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

from teacher_service import convert
from teacher_service.api import MAX_RESULTS_PER_MESSAGE
from teacher_service.api import teacher_pb2 as pb
from teacher_service.errors import DeadlineExceededError, ResourceExhaustedError, UnavailableError
from teacher_service.models import EpisodeReport, ReportAck
from teacher_service.registry import Registry

__all__ = ["DEFAULT_MAX_STREAMS", "DEFAULT_OPEN_TIMEOUT_S", "TeacherServicer"]

DEFAULT_MAX_STREAMS = 512
"""Streams (RunEpisodes and WatchCurriculum calls) open at once: ``--max-workers``."""

DEFAULT_OPEN_TIMEOUT_S = 10.0
"""How long a RunEpisodes call may take to send its ``open``: ``--open-timeout``."""

DEFAULT_DRAIN_S = 1.0
"""At shutdown, how long an idle episode stream waits for its client's next message, to
end in answer to it (see :meth:`TeacherServicer._idle`); at most the grace period."""

SHUTTING_DOWN = "the teacher service is shutting down"

_POOL_PAGE_HEADROOM_BYTES = 1024
"""What a Pool page leaves of the message limit for its other fields (ids, next_start)."""

_T = TypeVar("_T")


class _StreamSlot:
    """One of the servicer's stream slots, held by one call until it ends.

    Given back exactly once: when the handler's code leaves, or at the latest when grpc
    says the call is over (a cancelled call's generator may be closed only later).
    """

    def __init__(self, servicer: TeacherServicer, context: Any) -> None:
        self._servicer: TeacherServicer | None = servicer
        servicer.open_streams += 1
        add_done_callback = getattr(context, "add_done_callback", None)
        if add_done_callback is not None:
            add_done_callback(lambda _context: self.release())

    def release(self) -> None:
        if self._servicer is not None:
            self._servicer.open_streams -= 1
            self._servicer = None


class TeacherServicer:
    """One coroutine per RPC of ``classroom.v1.TeacherService``."""

    def __init__(
        self,
        registry: Registry,
        stopping: threading.Event,
        *,
        max_streams: int = DEFAULT_MAX_STREAMS,
        open_timeout_s: float | None = DEFAULT_OPEN_TIMEOUT_S,
    ) -> None:
        if max_streams < 1:
            raise ValueError(f"max_streams must be at least 1, not {max_streams}")
        if open_timeout_s is not None and not open_timeout_s > 0:
            raise ValueError(f"open_timeout_s must be > 0 (or None), not {open_timeout_s}")
        self.registry = registry
        self.stopping = stopping
        self.max_streams = max_streams
        self.open_timeout_s = open_timeout_s
        self.open_streams = 0
        """RunEpisodes and WatchCurriculum calls holding a slot now."""
        self.drain_s = DEFAULT_DRAIN_S
        """At shutdown, how long an idle episode stream waits for its client's next
        message before it ends (see :meth:`_idle`); the server sets it."""
        self._idle_streams: dict[asyncio.Task[Any], tuple[asyncio.Timeout, bool]] = {}

    def check_store(self) -> None:
        """Refuse any call with UNAVAILABLE once the store failed, reads included: memory
        is ahead of the file then, and a read would show what was never acknowledged."""
        failed = self.registry.failed
        if failed is not None:
            raise UnavailableError(f"the teacher service lost its store: {failed}")

    def _report(self, result: pb.EpisodeResult) -> EpisodeReport:
        """A result as the registry takes it. The task values a report repeats are
        refused before they are converted when there are more than a task space has
        (each became a Python float: 110 MB for a 15 MB report)."""
        count, most = len(result.task), self.registry.limits.max_dimensions
        if count > most:
            raise ValueError(
                f"a reported task has at most {most} values (the server's max_dimensions), "
                f"got {count:,}"
            )
        episode, answer = convert.episode_from_proto(result)
        return EpisodeReport(
            result.task_id, result.reward, list(result.task) or None, episode, answer
        )

    def _stream_slot(self, method: str, context: Any) -> _StreamSlot:
        """A slot for a new stream, or RESOURCE_EXHAUSTED when all of them are taken."""
        if self.open_streams >= self.max_streams:
            raise ResourceExhaustedError(
                f"{method} refused: all {self.max_streams} stream slots are in use "
                "(RunEpisodes and WatchCurriculum calls; the server's --max-workers); "
                "retry later"
            )
        return _StreamSlot(self, context)

    # -- classrooms and students -----------------------------------------------------

    async def CreateClassroom(
        self, request: pb.CreateClassroomRequest, context: Any
    ) -> pb.Classroom:
        spec = convert.classroom_spec_from_proto(request)
        return convert.classroom_to_proto(await self.registry.create_classroom(spec))

    async def GetClassroom(self, request: pb.GetClassroomRequest, context: Any) -> pb.Classroom:
        info = await self.registry.get_classroom(request.classroom_id)
        return convert.classroom_to_proto(info)

    async def ListClassrooms(
        self, request: pb.ListClassroomsRequest, context: Any
    ) -> pb.ListClassroomsResponse:
        classrooms = await self.registry.list_classrooms()
        return pb.ListClassroomsResponse(
            classrooms=[convert.classroom_to_proto(c) for c in classrooms]
        )

    async def DeleteClassroom(
        self, request: pb.DeleteClassroomRequest, context: Any
    ) -> pb.DeleteClassroomResponse:
        await self.registry.delete_classroom(request.classroom_id)
        return pb.DeleteClassroomResponse()

    async def AddStudent(self, request: pb.AddStudentRequest, context: Any) -> pb.Student:
        if not request.HasField("teacher"):
            raise ValueError("AddStudent needs a teacher (algorithm and seed)")
        prior, prior_from = None, None
        source = request.prior.WhichOneof("source") if request.HasField("prior") else None
        if source == "from_student":
            prior_from = request.prior.from_student
        elif source == "uploaded":
            prior = convert.prior_from_proto(request.prior.uploaded)
        from_pool = tuple(request.prior.classroom.kinds) if source == "classroom" else None
        plan = None
        if request.HasField("assessments"):
            plan = convert.plan_from_proto(request.assessments)
        info = await self.registry.add_student(
            request.classroom_id,
            request.student_id,
            convert.teacher_spec_from_proto(request.teacher),
            prior=prior,
            prior_from=prior_from,
            from_pool=from_pool,
            assessments=plan,
        )
        return convert.student_to_proto(info)

    async def GetStudent(self, request: pb.GetStudentRequest, context: Any) -> pb.Student:
        info = await self.registry.get_student(request.classroom_id, request.student_id)
        return convert.student_to_proto(info)

    # -- curriculum --------------------------------------------------------------------

    async def GetCurriculumState(
        self, request: pb.GetCurriculumStateRequest, context: Any
    ) -> pb.CurriculumState:
        view = await self.registry.curriculum(
            request.classroom_id, request.student_id, request.recent_limit
        )
        return convert.curriculum_to_proto(view)

    async def ExportPrior(self, request: pb.ExportPriorRequest, context: Any) -> pb.Prior:
        prior = await self.registry.export_prior(request.classroom_id, request.student_id)
        return convert.prior_to_proto(prior)

    async def WatchCurriculum(
        self, request: pb.WatchCurriculumRequest, context: Any
    ) -> AsyncIterator[pb.CurriculumState]:
        cid, sid = request.classroom_id, request.student_id
        slot = self._stream_slot("WatchCurriculum", context)
        try:
            watch = await self.registry.watch(cid, sid, request.recent_limit)
            try:
                yield convert.curriculum_to_proto(watch.view)
                while True:
                    # At shutdown: UNAVAILABLE, so that the client watches the next server.
                    changed = await self._idle(watch.changes.get, client_writes=False)
                    if changed is None:  # deleted, or the service closes: say which
                        self.registry.check_student(cid, sid)
                        return
                    yield convert.curriculum_to_proto(changed)
            finally:
                watch.cancel()
        finally:
            slot.release()

    # -- classroom teaching ------------------------------------------------------------

    async def GetAssessmentPlan(
        self, request: pb.GetAssessmentPlanRequest, context: Any
    ) -> pb.AssessmentPlan:
        plan = await self.registry.assessment_plan(request.classroom_id, request.student_id)
        return convert.plan_to_proto(plan)

    async def ReportAssessment(
        self, request: pb.ReportAssessmentRequest, context: Any
    ) -> pb.ReportAssessmentResponse:
        if not request.HasField("assessment"):
            raise ValueError("ReportAssessment needs an assessment (kind, episode, returns)")
        assessment = convert.assessment_from_proto(request.assessment)
        ack = await self.registry.report_assessment(
            request.classroom_id, request.student_id, assessment
        )
        return convert.assessment_ack_to_proto(ack)

    async def AddToPool(self, request: pb.AddToPoolRequest, context: Any) -> pb.PoolMember:
        member = await self.registry.add_to_pool(request.classroom_id, request.student_id)
        return convert.pool_member_to_proto(member)

    async def GetPool(self, request: pb.GetPoolRequest, context: Any) -> pb.Pool:
        """The elders from ``request.start`` on, as many as fit in one message (at least
        one: a pre-test is accepted only if one elder's profiles fit, see
        :func:`teacher_service.registry.limits.max_pretest_tasks`)."""
        members = self.registry.pool(request.classroom_id)
        budget = self.registry.limits.max_message_bytes - _POOL_PAGE_HEADROOM_BYTES
        page: list[pb.PoolMember] = []
        size = 0
        position = request.start
        while position < len(members):
            member = convert.pool_member_to_proto(members[position])
            size += member.ByteSize() + 6  # its tag and length
            if page and size > budget:
                break
            page.append(member)
            position += 1
        return pb.Pool(
            classroom_id=request.classroom_id,
            members=page,
            next_start=position if position < len(members) else 0,
        )

    # -- tasks and episodes ------------------------------------------------------------

    async def SampleTask(self, request: pb.SampleTaskRequest, context: Any) -> pb.Task:
        task = await self.registry.sample_task(
            request.classroom_id, request.student_id, request.request_id
        )
        return convert.task_to_proto(task)

    async def ReportEpisode(
        self, request: pb.ReportEpisodeRequest, context: Any
    ) -> pb.ReportEpisodeResponse:
        if not request.HasField("result"):
            raise ValueError("ReportEpisode needs a result (task_id and reward)")
        report = self._report(request.result)
        (ack,) = await self.registry.report_episodes(
            request.classroom_id, request.student_id, [report], request.next_task
        )
        if ack.value_request is not None:  # not applied: the values first (ValueRequest)
            value_request = convert.value_request_to_proto(ack.value_request)
            return pb.ReportEpisodeResponse(value_request=value_request)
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
        slot = self._stream_slot("RunEpisodes", context)
        try:
            try:
                first = await self._idle(lambda: anext(requests, None), timeout=self.open_timeout_s)
            except TimeoutError:
                raise DeadlineExceededError(
                    f"RunEpisodes sent no 'open' within {self.open_timeout_s:g} s (the server's "
                    "--open-timeout): the first message must say which student, at once"
                ) from None
            if first is None:
                return
            if first.WhichOneof("kind") != "open":
                raise ValueError("the first message of RunEpisodes must be 'open' (which student)")
            classroom_id, student_id = first.open.classroom_id, first.open.student_id
            registry = self.registry
            registry.check_student(classroom_id, student_id)
            if first.open.first_task:
                task = await registry.sample_task(classroom_id, student_id)
                yield pb.RunEpisodesResponse(task=convert.task_to_proto(task))
            else:
                yield pb.RunEpisodesResponse()
            while (request := await self._idle(lambda: anext(requests, None))) is not None:
                kind = request.WhichOneof("kind")
                if kind == "result":
                    reports = [self._report(request.result)]
                elif kind == "results":
                    reports = self._reports(request.results)
                else:
                    raise ValueError("RunEpisodes takes one 'open' message, then only results")
                acks = await registry.report_episodes(
                    classroom_id, student_id, reports, next_task=True, reissue=True
                )
                yield _answer(acks, several=kind == "results")
        finally:
            slot.release()

    def _reports(self, message: pb.EpisodeResults) -> list[EpisodeReport]:
        count = len(message.results)
        if not 1 <= count <= MAX_RESULTS_PER_MESSAGE:
            raise ValueError(
                f"an EpisodeResults message holds 1 to {MAX_RESULTS_PER_MESSAGE:,} results, "
                f"got {count:,}"
            )
        return [self._report(result) for result in message.results]

    async def _idle(
        self,
        waiting: Callable[[], Awaitable[_T]],
        timeout: float | None = None,
        *,
        client_writes: bool = True,
    ) -> _T:
        """Await ``waiting()`` (a stream's next message, a watch's next change) as an idle
        stream, which a shutdown ends with UNAVAILABLE without waiting out its grace.

        An episode stream is idle between a student's reports (a whole episode, often
        seconds), and a stream that never sent its ``open`` is idle from the start, so a
        draining server would otherwise wait out its whole grace period. Every answered
        report is already committed; the client re-opens the stream to the restarted
        server (:class:`teacher_service.client.sync.EpisodeStream` does). A stream that is not
        idle (its report is being applied or committed) is not interrupted: it gets the
        grace period, and is idle after its answer.

        At shutdown a stream whose client writes (``client_writes``: RunEpisodes) waits
        up to :attr:`drain_s` for the client's next message, and ends with UNAVAILABLE in
        answer to it, without applying it (the client sends it again to the next server).
        Ending the call while the client is writing would let grpc fail that write on the
        client's side with INTERNAL ('Internal error from Core') instead of the status;
        in answer to a message received, the client is reading and gets UNAVAILABLE. A
        client still silent after ``drain_s`` (running an episode) is ended then. A watch
        ends at once. ``timeout`` (seconds) raises ``TimeoutError`` after that long.
        """
        task = asyncio.current_task()
        assert task is not None
        if self.stopping.is_set():
            if not client_writes:
                raise UnavailableError(SHUTTING_DOWN)
            timeout = self.drain_s if timeout is None else min(timeout, self.drain_s)
        deadline = None if timeout is None else asyncio.get_running_loop().time() + timeout
        try:
            async with asyncio.timeout_at(deadline) as scope:
                self._idle_streams[task] = (scope, client_writes)
                try:
                    result = await waiting()
                finally:
                    del self._idle_streams[task]
        except TimeoutError:
            if self.stopping.is_set():
                raise UnavailableError(SHUTTING_DOWN) from None
            self.check_store()  # a watch ended by end_watches
            raise
        if self.stopping.is_set():
            # Received, not applied: the client waits for this answer now, so it reads it.
            raise UnavailableError(SHUTTING_DOWN)
        return result

    def end_watches(self) -> None:
        """(On the loop, once the store failed.) End the watches waiting for a change with
        UNAVAILABLE: none will come. Episode streams end at their next message."""
        now = asyncio.get_running_loop().time()
        for scope, client_writes in list(self._idle_streams.values()):
            if not client_writes:
                scope.reschedule(now)

    def drain_idle_streams(self) -> None:
        """(On the loop, once :attr:`stopping` is set.) End the idle streams (see
        :meth:`_idle`): episode streams within :attr:`drain_s`, watches at once."""
        now = asyncio.get_running_loop().time()
        for scope, client_writes in list(self._idle_streams.values()):
            end = now + self.drain_s if client_writes else now
            when = scope.when()
            scope.reschedule(end if when is None else min(when, end))


def _answer(acks: list[ReportAck], several: bool) -> pb.RunEpisodesResponse:
    """The episode stream's response to the acks of one message: the next task of each
    report applied, or the value request alone of the report that needs values first
    (:meth:`Episodes.report_episodes` returns it alone)."""
    wanted = acks[0].value_request
    if wanted is not None:
        return pb.RunEpisodesResponse(value_request=convert.value_request_to_proto(wanted))
    response = pb.RunEpisodesResponse(
        episodes=acks[-1].episodes,
        curriculum_changed=any(ack.curriculum_changed for ack in acks),
    )
    for ack in acks:
        nxt = ack.next
        assert nxt is not None  # an episode stream's reports all get one (reissue)
        # Filled in place: no Task message built, then copied in.
        task = response.answers.add(duplicate=ack.duplicate).task if several else response.task
        task.task_id = nxt.task_id
        task.values.extend(nxt.values.tolist())
    if not several:
        response.duplicate = acks[0].duplicate
    return response
