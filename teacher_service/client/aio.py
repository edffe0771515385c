"""``AsyncTeacherClient``: the Python client of the teacher service, on grpc.aio.

>>> async with AsyncTeacherClient("127.0.0.1:50051") as client:
...     task = await client.sample_task("walker", "s0")
...     ack = await client.report_episode("walker", "s0", task.task_id, 12.5, next_task=True)
...     async with client.episodes("walker", "s0") as stream:
...         task = await stream.first()
...         task = await stream.report(task.task_id, 3.0)
...     async for view in client.watch_curriculum("walker", "s0", timeout=60):
...         print(view.state.version)

This module is the client's one implementation: each RPC's request is built, sent and its
answer read in the method that calls it. The blocking
:class:`~teacher_service.client.sync.TeacherClient` has the same methods, arguments,
docstrings and errors because it drives these coroutines (one typed line a method), so a
new unary RPC is written here, plus that one line in :mod:`.sync`.

Every call carries a deadline (``timeout``). Unary calls that are safe to repeat are
retried on UNAVAILABLE by gRPC itself, from the retry policy in the channel's service
config (:mod:`teacher_service.client.channel`); the episode stream, which gRPC cannot retry
once it has answered, reconnects through :func:`teacher_service.client.retry.retry_async`
and re-sends what it had not seen answered (its last report, or the episodes of a
``report_many`` not yet answered). Server errors come back as the domain exceptions of
:mod:`teacher_service.errors` (``ValueError`` for INVALID_ARGUMENT).

The channel is made on first use, in the event loop that uses it (grpc.aio channels
belong to their loop): use one client per event loop.
"""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from teacher_service import convert
from teacher_service.api import MAX_RESULTS_PER_MESSAGE, SERVICE_NAME
from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.client import calls
from teacher_service.client.channel import ConfiguredClient
from teacher_service.client.retry import retry_async
from teacher_service.errors import error_for
from teacher_service.models import (
    DEFAULT_REWARD_RANGE,
    Assessment,
    AssessmentAck,
    AssessmentPlan,
    ClassroomInfo,
    CurriculumView,
    IssuedTask,
    PoolMember,
    ReportAck,
    StudentInfo,
    ValueRequest,
)
from teacher_service.teachers.prior import Prior

__all__ = ["AsyncEpisodeStream", "AsyncTeacherClient"]


class AsyncTeacherClient(ConfiguredClient):
    """A grpc.aio connection to one teacher service; arguments as
    :class:`~teacher_service.client.sync.TeacherClient`'s. Pickles as its configuration."""

    def _connections(self) -> None:
        self._channel: grpc.aio.Channel | None = None
        self._stub: Any = None
        self._health: Any = None

    # -- plumbing ------------------------------------------------------------------------

    def _connect(self) -> grpc.aio.Channel:
        if self._channel is None:
            self._channel = self.config.aio_channel()
            self._stub = pb_grpc.TeacherServiceStub(self._channel)
            self._health = health_pb2_grpc.HealthStub(self._channel)
        return self._channel

    @property
    def _teacher(self) -> Any:
        """The TeacherService stub (its channel made on first use, in the running loop)."""
        if self._stub is None:
            self._connect()
        return self._stub

    async def close(self) -> None:
        """Close the channel (a later call opens another)."""
        if self._channel is not None:
            await self._channel.close()
        self._channel = None
        self._stub = self._health = None

    async def __aenter__(self) -> AsyncTeacherClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _send(self, rpc: Callable[..., Awaitable[Any]], request: Any) -> Any:
        """``rpc(request)`` with the client's deadline and token (the channel retries it
        where that is safe): its answer, or the server's error as a domain exception."""
        try:
            return await rpc(request, timeout=self.timeout, metadata=self.config.metadata)
        except grpc.RpcError as error:
            raise error_for(error.code(), error.details() or "") from None

    # -- health ----------------------------------------------------------------------

    async def health(self) -> str:
        """``"SERVING"`` or ``"NOT_SERVING"`` (health needs no token)."""
        self._connect()
        request = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
        response = await self._send(self._health.Check, request)
        return str(health_pb2.HealthCheckResponse.ServingStatus.Name(response.status))

    async def wait_ready(self, timeout: float = 10.0) -> None:
        """Wait until the channel connects (e.g. right after starting a server); raises
        ``TimeoutError`` after ``timeout`` seconds."""
        await asyncio.wait_for(self._connect().channel_ready(), timeout)

    # -- classrooms and students -----------------------------------------------------

    async def create_classroom(
        self,
        classroom_id: str,
        low: Sequence[float],
        high: Sequence[float],
        names: Sequence[str] = (),
        reward_range: Sequence[float] = DEFAULT_REWARD_RANGE,
    ) -> ClassroomInfo:
        request = pb.CreateClassroomRequest(
            classroom_id=classroom_id,
            task_space=pb.TaskSpace(names=list(names), low=list(low), high=list(high)),
            reward_range=pb.RewardRange(low=reward_range[0], high=reward_range[1]),
        )
        response = await self._send(self._teacher.CreateClassroom, request)
        return convert.classroom_from_proto(response)

    async def get_classroom(self, classroom_id: str) -> ClassroomInfo:
        request = pb.GetClassroomRequest(classroom_id=classroom_id)
        return convert.classroom_from_proto(await self._send(self._teacher.GetClassroom, request))

    async def list_classrooms(self) -> list[ClassroomInfo]:
        response = await self._send(self._teacher.ListClassrooms, pb.ListClassroomsRequest())
        return [convert.classroom_from_proto(c) for c in response.classrooms]

    async def delete_classroom(self, classroom_id: str) -> None:
        request = pb.DeleteClassroomRequest(classroom_id=classroom_id)
        await self._send(self._teacher.DeleteClassroom, request)

    async def add_student(
        self,
        classroom_id: str,
        student_id: str,
        algorithm: str,
        seed: int,
        hyperparameters: dict[str, Any] | None = None,
        prior_from: str | None = None,
        prior: Prior | None = None,
        from_pool: Sequence[str] | None = None,
        assessments: AssessmentPlan | None = None,
    ) -> StudentInfo:
        """Add a student; IN/AGAIN need ``prior_from`` (a student id) or ``prior``;
        classroom-again learns from the classroom's pool: ``from_pool`` names the kinds of
        elders it may learn from (``None``, the default, or ``()``: every elder).
        ``assessments``: the assessments it takes (classroom teaching). A classroom-again
        student's pre-test follows its hyperparameters ``pretest_grid`` and
        ``pretrain_episodes``, which must be the elders' (a plan only adds its ``kind``
        and ``join_pool``)."""
        request = pb.AddStudentRequest(
            classroom_id=classroom_id,
            student_id=student_id,
            teacher=pb.TeacherSpec(
                algorithm=algorithm,
                seed=seed,
                hyperparameters=convert.hyperparameters_to_proto(hyperparameters or {}),
            ),
        )
        if prior_from is not None:
            request.prior.from_student = prior_from
        elif prior is not None:
            if not isinstance(prior, Prior):
                raise TypeError(
                    f"prior must be a Prior (export_prior() returns one; Prior.from_dict "
                    f"parses its JSON form), got {type(prior).__name__}"
                )
            request.prior.uploaded.CopyFrom(convert.prior_to_proto(prior))
        elif from_pool is not None:
            request.prior.classroom.kinds.extend(from_pool)
        if assessments is not None:
            request.assessments.CopyFrom(convert.plan_to_proto(assessments))
        return convert.student_from_proto(await self._send(self._teacher.AddStudent, request))

    async def get_student(self, classroom_id: str, student_id: str) -> StudentInfo:
        request = pb.GetStudentRequest(classroom_id=classroom_id, student_id=student_id)
        return convert.student_from_proto(await self._send(self._teacher.GetStudent, request))

    # -- classroom teaching ------------------------------------------------------------

    async def assessment_plan(self, classroom_id: str, student_id: str) -> AssessmentPlan:
        """The student's assessment plan with its pre-test tasks (``tasks``, shape (n, d))
        and the assessments it has taken (``taken``)."""
        request = pb.GetAssessmentPlanRequest(classroom_id=classroom_id, student_id=student_id)
        return convert.plan_from_proto(await self._send(self._teacher.GetAssessmentPlan, request))

    async def report_assessment(
        self,
        classroom_id: str,
        student_id: str,
        kind: str,
        episode: int,
        returns: Sequence[float] | np.ndarray,
    ) -> AssessmentAck:
        """Record an assessment (``kind``: ``"pretest"`` or ``"final"``): the returns on
        the pre-test tasks at ``episode``; safe to retry (a repeat is a duplicate)."""
        assessment = Assessment(kind, int(episode), np.asarray(returns, dtype=np.float64))
        request = pb.ReportAssessmentRequest(
            classroom_id=classroom_id,
            student_id=student_id,
            assessment=convert.assessment_to_proto(assessment),
        )
        response = await self._send(self._teacher.ReportAssessment, request)
        return convert.assessment_ack_from_proto(response)

    async def add_to_pool(self, classroom_id: str, student_id: str) -> PoolMember:
        """Make the student an elder of its classroom's pool."""
        request = pb.AddToPoolRequest(classroom_id=classroom_id, student_id=student_id)
        return convert.pool_member_from_proto(await self._send(self._teacher.AddToPool, request))

    async def pool(self, classroom_id: str) -> list[PoolMember]:
        """The classroom's elders, in the order they joined (GetPool, page by page)."""
        members: list[PoolMember] = []
        start = 0
        while True:
            request = pb.GetPoolRequest(classroom_id=classroom_id, start=start)
            page = await self._send(self._teacher.GetPool, request)
            members.extend(convert.pool_member_from_proto(m) for m in page.members)
            if not page.next_start:
                return members
            if page.next_start <= start:  # a server that sent the same page again
                raise ValueError(f"GetPool paged back from {start} to {page.next_start}")
            start = int(page.next_start)

    # -- tasks and episodes ------------------------------------------------------------

    async def sample_task(
        self, classroom_id: str, student_id: str, request_id: str | None = None
    ) -> IssuedTask:
        """A new task; retries of this call (same ``request_id``, a fresh one by default)
        get the same task back, so pass your own when you retry it yourself."""
        request = pb.SampleTaskRequest(
            classroom_id=classroom_id,
            student_id=student_id,
            request_id=request_id or calls.new_request_id(),
        )
        return convert.task_from_proto(await self._send(self._teacher.SampleTask, request))

    async def report_episode(
        self,
        classroom_id: str,
        student_id: str,
        task_id: str,
        reward: float,
        next_task: bool = False,
        task: Sequence[float] | np.ndarray | None = None,
        steps: int = 0,
        initial_observation: Any = None,
        value_fn: calls.ValueFunction | None = None,
        success: bool | None = None,
    ) -> ReportAck:
        """Report one episode; safe to retry (applied once per task id).

        ``steps``, ``initial_observation`` and ``value_fn`` are for a teacher that learns
        from the student's value estimates (self-paced; the others ignore them): the
        episode's environment steps, the observation it started from, and
        ``value_fn(observations) -> values`` (the current policy's, one per row), which
        answers the service when this report reaches one of the teacher's update points
        (a ValueRequest: the report is then sent again with the values). Without
        ``value_fn`` such a request raises :class:`~teacher_service.client.calls.
        ValuesNeededError`, the report not applied. ``success``: whether the episode
        reached its goal, for a teacher that learns from a binary success (goal-gan,
        setter-solver); None leaves it to the teacher's ``success_threshold``. The
        asyncio client also takes a coroutine function as ``value_fn``.
        """
        result = calls.result(task_id, reward, task, steps, initial_observation, success=success)
        request = pb.ReportEpisodeRequest(
            classroom_id=classroom_id, student_id=student_id, result=result, next_task=next_task
        )
        for _ in range(calls.MAX_VALUE_ROUNDS + 1):
            response = await self._send(self._teacher.ReportEpisode, request)
            ack = convert.report_ack_from_proto(response)
            if ack.value_request is None:
                return ack
            request.result.values.CopyFrom(await _value_answer(ack.value_request, value_fn))
        raise calls.values_asked_too_often(calls.MAX_VALUE_ROUNDS)

    def episodes(
        self,
        classroom_id: str,
        student_id: str,
        stream_timeout: float = 3600.0,
        value_fn: calls.ValueFunction | None = None,
    ) -> AsyncEpisodeStream:
        """An episode stream (RunEpisodes) for a training loop; use it as a context manager
        (``async with``). ``value_fn``: the student's value estimates, for a teacher that
        asks for them (see :meth:`report_episode`)."""
        return AsyncEpisodeStream(self, classroom_id, student_id, stream_timeout, value_fn)

    # -- curriculum --------------------------------------------------------------------

    async def curriculum(
        self, classroom_id: str, student_id: str, recent: int = 100
    ) -> CurriculumView:
        request = pb.GetCurriculumStateRequest(
            classroom_id=classroom_id, student_id=student_id, recent_limit=recent
        )
        response = await self._send(self._teacher.GetCurriculumState, request)
        return convert.curriculum_from_proto(response)

    async def export_prior(self, classroom_id: str, student_id: str) -> Prior:
        """The student's C_raw/R_raw prior, as ``teacher.export_prior()`` returns it."""
        request = pb.ExportPriorRequest(classroom_id=classroom_id, student_id=student_id)
        return convert.prior_from_proto(await self._send(self._teacher.ExportPrior, request))

    async def watch_curriculum(
        self, classroom_id: str, student_id: str, recent: int = 0, timeout: float = 3600.0
    ) -> AsyncIterator[CurriculumView]:
        """The current curriculum, then one more on every refit or advance, until ``timeout``.

        A server that stops (or loses its store) ends it with :class:`UnavailableError`:
        watch again, on the next server."""
        request = pb.WatchCurriculumRequest(
            classroom_id=classroom_id, student_id=student_id, recent_limit=recent
        )
        call = self._teacher.WatchCurriculum(
            request, timeout=timeout, metadata=self.config.metadata
        )
        try:
            async for message in call:
                yield convert.curriculum_from_proto(message)
        except grpc.RpcError as error:
            if error.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                return
            raise error_for(error.code(), error.details() or "") from None
        finally:
            call.cancel()


class _StreamBroke(Exception):
    """The episode stream ended without an answer; reopen it."""

    def __init__(self, code: grpc.StatusCode, details: str, unsent: bool = False) -> None:
        super().__init__(details)
        self.code = code
        self.details = details
        self.unsent = unsent
        """grpc.aio could not send the message, and put its own INTERNAL status in place
        of the call's (see :meth:`AsyncEpisodeStream._refusal`)."""


def _stream_transient(error: BaseException) -> bool:
    """What reopens an episode stream: the server went away, or the stream's deadline."""
    return isinstance(error, _StreamBroke) and error.code in (
        grpc.StatusCode.UNAVAILABLE,
        grpc.StatusCode.DEADLINE_EXCEEDED,
    )


class AsyncEpisodeStream:
    """One student's RunEpisodes stream: ``first()``, then ``report()`` per episode (or
    ``report_many()`` for several at once).

    The stream lives at most ``stream_timeout`` seconds (its deadline); when it breaks
    (UNAVAILABLE, or that deadline) :meth:`report` reopens it and re-sends the report
    (:meth:`report_many`: the episodes not yet answered), which the server applies once
    and answers with the same next task. One stream serves one thread at a time (its
    reports are one exchange after another); give each thread its own.
    """

    def __init__(
        self,
        client: AsyncTeacherClient,
        classroom_id: str,
        student_id: str,
        stream_timeout: float,
        value_fn: calls.ValueFunction | None = None,
    ) -> None:
        self.client = client
        self.classroom_id = classroom_id
        self.student_id = student_id
        self.stream_timeout = stream_timeout
        self.value_fn = value_fn
        """Answers the service's value requests (see :meth:`AsyncTeacherClient.report_episode`)."""
        self.last: pb.RunEpisodesResponse | None = None
        """The latest response: ``duplicate``, ``episodes``, ``curriculum_changed``."""
        self._call: Any = None

    async def __aenter__(self) -> AsyncEpisodeStream:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the call (the next report opens another)."""
        if self._call is not None:
            self._call.cancel()
        self._call = None

    async def _exchange(self, request: pb.RunEpisodesRequest) -> pb.RunEpisodesResponse:
        call = self._call
        try:
            await call.write(request)
        except asyncio.InvalidStateError:
            pass  # the call had already ended: the read below raises its status
        except grpc.RpcError:
            # The message did not go out. grpc.aio then replaces the status the server
            # may be sending with its own INTERNAL one; other codes are the real ones.
            if await call.code() == grpc.StatusCode.INTERNAL:
                raise _StreamBroke(
                    grpc.StatusCode.UNAVAILABLE,
                    "could not send on the episode stream (the server went away)",
                    unsent=True,
                ) from None
        try:
            response = await call.read()
        except grpc.RpcError:
            response = grpc.aio.EOF
        if response is grpc.aio.EOF:
            code = await call.code()
            details = await call.details()
            if code == grpc.StatusCode.OK or code is None:
                code, details = grpc.StatusCode.UNAVAILABLE, "the episode stream ended"
            raise _StreamBroke(code, details or "")
        return response

    async def _open(self, first_task: bool) -> pb.RunEpisodesResponse:
        self.close()
        opening = pb.RunEpisodesRequest(
            open=pb.RunEpisodesRequest.Open(
                classroom_id=self.classroom_id, student_id=self.student_id, first_task=first_task
            )
        )
        self._call = self.client._teacher.RunEpisodes(
            timeout=self.stream_timeout, metadata=self.client.config.metadata
        )
        try:
            return await self._exchange(opening)
        except _StreamBroke as error:
            if not error.unsent:
                raise
            refusal = await self._refusal()
            if refusal is None:
                raise
            raise _StreamBroke(*refusal) from None

    async def _refusal(self) -> tuple[grpc.StatusCode, str] | None:
        """Why the server refused the stream before its opening went out, if it did.

        A server that refuses a call at once (UNAUTHENTICATED, RESOURCE_EXHAUSTED) can
        end it before the client's first message is sent; grpc.aio then reports its own
        INTERNAL status instead of the server's. A second call, on the same method with
        the same token, that sends no message at all cannot lose its status that way: a
        server that refuses the call says why, one that would take it ends it at once
        (OK: the stream broke on the way, reopen it; None is returned then)."""
        probe = self.client._teacher.RunEpisodes(
            timeout=self.client.timeout, metadata=self.client.config.metadata
        )
        try:
            await probe.done_writing()
            code = await probe.code()
            details = await probe.details()
        finally:
            probe.cancel()
        return None if code == grpc.StatusCode.OK else (code, details or "")

    async def _with_retries(
        self, step: Callable[[], Awaitable[pb.RunEpisodesResponse]]
    ) -> pb.RunEpisodesResponse:
        try:
            response = await retry_async(
                step,
                self.client.config.backoff,
                _stream_transient,
                on_retry=lambda error, sleep_s: self.close(),
            )
        except _StreamBroke as error:
            self.close()  # any failure ends the call: the next report reopens the stream
            raise error_for(error.code, error.details) from None
        self.last = response
        return response

    async def _answer(self, message: pb.ValueRequest) -> pb.ValueAnswer:
        """:attr:`value_fn`'s answer to the service's value request; should it fail, the
        call ends (the server waits for this answer: the next report starts afresh)."""
        wanted = convert.value_request_from_proto(message)
        try:
            return await _value_answer(wanted, self.value_fn)
        except BaseException:
            self.close()
            raise

    async def first(self) -> IssuedTask:
        """Open the stream and get the first task."""
        response = await self._with_retries(lambda: self._open(first_task=True))
        return convert.task_from_proto(response.task)

    async def report(
        self,
        task_id: str,
        reward: float,
        task: Sequence[float] | np.ndarray | None = None,
        steps: int = 0,
        initial_observation: Any = None,
        success: bool | None = None,
    ) -> IssuedTask:
        """Report the episode of ``task_id`` and get the next task. ``steps`` and
        ``initial_observation``: for a teacher that learns from value estimates, whose
        requests :attr:`value_fn` answers on the stream before the next task comes;
        ``success``: as :meth:`AsyncTeacherClient.report_episode`'s."""
        result = calls.result(task_id, reward, task, steps, initial_observation, success=success)
        request = pb.RunEpisodesRequest(result=result)

        async def step() -> pb.RunEpisodesResponse:
            if self._call is None:
                await self._open(first_task=False)
            response = await self._exchange(request)
            for _ in range(calls.MAX_VALUE_ROUNDS):
                if not response.HasField("value_request"):
                    return response
                answer = await self._answer(response.value_request)
                valued = pb.RunEpisodesRequest()
                valued.result.CopyFrom(result)
                valued.result.values.CopyFrom(answer)
                response = await self._exchange(valued)
            if response.HasField("value_request"):
                self.close()
                raise calls.values_asked_too_often(calls.MAX_VALUE_ROUNDS)
            return response

        return convert.task_from_proto((await self._with_retries(step)).task)

    async def report_many(
        self,
        task_ids: Sequence[str],
        rewards: Sequence[float] | np.ndarray,
        steps: Sequence[int] | np.ndarray | None = None,
        initial_observations: Sequence[Any] | np.ndarray | None = None,
        successes: Sequence[bool | None] | np.ndarray | None = None,
    ) -> list[IssuedTask]:
        """Report several episodes at once (one EpisodeResults message, where a vector
        environment's copies ended together) and get the next task of each, in their
        order: applied exactly as the same reports sent one by one with :meth:`report`,
        in one durable step of the service. The other arguments are per episode, as
        :meth:`report`'s; a value request is answered on the stream (by :attr:`value_fn`)
        and the episodes from the one that needed it on are sent again, it with its
        values. More than the server's 1,024 per message go as several messages. A break
        reopens the stream and sends the episodes not yet answered. A refused episode (a
        task never issued, or expired) raises; the episodes before it were applied, and
        sending them again returns their next tasks (as duplicates)."""
        count = len(task_ids)
        if len(rewards) != count or any(
            column is not None and len(column) != count
            for column in (steps, initial_observations, successes)
        ):
            raise ValueError(f"report_many needs one value per episode in each argument ({count})")
        results = [
            calls.result(
                task_ids[i],
                rewards[i],
                None,
                0 if steps is None else int(steps[i]),
                None if initial_observations is None else initial_observations[i],
                success=None if successes is None else successes[i],
            )
            for i in range(count)
        ]
        answered: list[pb.EpisodeAnswer] = []

        async def step() -> pb.RunEpisodesResponse:
            """Send what is not answered yet until all of it is (the server answers the
            results before one that needs values, then that one's value request alone)."""
            if self._call is None:
                await self._open(first_task=False)
            pending, asked = results[len(answered) :], 0
            while True:
                # At most MAX_RESULTS_PER_MESSAGE a message: the server's bound.
                batch = pb.EpisodeResults(results=pending[:MAX_RESULTS_PER_MESSAGE])
                response = await self._exchange(pb.RunEpisodesRequest(results=batch))
                answered.extend(response.answers)
                pending = pending[len(response.answers) :]
                if not pending:
                    return response
                if not response.HasField("value_request"):
                    if not response.answers:
                        raise _StreamBroke(
                            grpc.StatusCode.INTERNAL, "the service answered no result"
                        )
                    asked = 0
                    continue
                asked += 1
                if asked > calls.MAX_VALUE_ROUNDS:
                    self.close()
                    raise calls.values_asked_too_often(calls.MAX_VALUE_ROUNDS)
                answer = await self._answer(response.value_request)
                valued = pb.EpisodeResult()
                valued.CopyFrom(pending[0])
                valued.values.CopyFrom(answer)
                pending = [valued, *pending[1:]]

        if count:
            await self._with_retries(step)
        return [convert.task_from_proto(answer.task) for answer in answered]


async def _value_answer(
    request: ValueRequest, value_fn: calls.ValueFunction | None
) -> pb.ValueAnswer:
    """:func:`calls.value_answer`, awaiting ``value_fn`` when it is a coroutine function."""
    if value_fn is not None and inspect.iscoroutinefunction(value_fn):
        values = await value_fn(request.observations)
        return calls.value_answer(request, lambda _observations: values)
    return calls.value_answer(request, value_fn)
