"""``TeacherClient``: the typed Python client of the teacher service.

>>> with TeacherClient("127.0.0.1:50051") as client:
...     client.create_classroom("walker", low=[0, 0], high=[3, 6], names=["height", "spacing"])
...     client.add_student("walker", "s0", "alp-gmm", seed=1)
...     with client.episodes("walker", "s0") as stream:
...         task = stream.first()
...         for _ in range(1000):
...             reward = run_episode(task.values)
...             task = stream.report(task.task_id, reward)

Every call carries a deadline (``timeout``); calls that are safe to repeat are retried on
UNAVAILABLE with exponential back-off. Reports are safe to repeat because the server
applies each task id once; the episode stream reconnects and re-sends its last report.
Server errors come back as the domain exceptions of :mod:`teacher_service.errors`
(``ValueError`` for INVALID_ARGUMENT).
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from teacher_service import convert
from teacher_service.api import SERVICE_NAME
from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.errors import error_for
from teacher_service.models import (
    DEFAULT_REWARD_RANGE,
    ClassroomInfo,
    CurriculumView,
    IssuedTask,
    ReportAck,
    StudentInfo,
)

__all__ = ["EpisodeStream", "TeacherClient"]

T = TypeVar("T")
_RETRYABLE = (grpc.StatusCode.UNAVAILABLE,)
_MAX_MESSAGE_BYTES = 16 * 1024 * 1024


class TeacherClient:
    """A connection to one teacher service.

    Args:
        address: ``host:port``.
        token: bearer token, when the server runs with ``--token-file``.
        tls: False (plaintext), True (TLS with the system's roots), or the PEM root
            certificate (bytes, or a path) that signed the server's certificate.
        timeout: deadline of every unary call, in seconds.
        retries: attempts on UNAVAILABLE for calls that are safe to repeat.
    """

    def __init__(
        self,
        address: str,
        token: str | None = None,
        tls: bool | bytes | str | Path = False,
        timeout: float = 10.0,
        retries: int = 5,
        backoff_s: float = 0.05,
        tls_server_name: str | None = None,
    ) -> None:
        self.address = address
        self.timeout = timeout
        self.retries = max(1, retries)
        self.backoff_s = backoff_s
        options: list[tuple[str, Any]] = [
            ("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
        ]
        if tls_server_name:
            options.append(("grpc.ssl_target_name_override", tls_server_name))
        self._options = options
        self._credentials: grpc.ChannelCredentials | None = None
        if tls is False:
            self._channel = grpc.insecure_channel(address, options=options)
        else:
            roots = None
            if isinstance(tls, bytes):
                roots = tls
            elif isinstance(tls, str | Path):
                roots = Path(tls).read_bytes()
            self._credentials = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(address, self._credentials, options=options)
        self._metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ()
        )
        self._stub = pb_grpc.TeacherServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    # -- plumbing ------------------------------------------------------------------------

    def close(self) -> None:
        self._channel.close()

    def _aio_channel(self) -> grpc.aio.Channel:
        """A grpc.aio channel to the same server, bound to the running event loop."""
        if self._credentials is None:
            return grpc.aio.insecure_channel(self.address, options=self._options)
        return grpc.aio.secure_channel(self.address, self._credentials, options=self._options)

    def __enter__(self) -> TeacherClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, method: Callable[..., T], request: Any, retry: bool = True) -> T:
        attempts = self.retries if retry else 1
        delay = self.backoff_s
        for attempt in range(attempts):
            try:
                return method(request, timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as error:
                code = error.code()
                if code in _RETRYABLE and attempt + 1 < attempts:
                    time.sleep(delay)
                    delay = min(2.0, delay * 2)
                    continue
                raise error_for(code, error.details()) from None
        raise AssertionError("unreachable")

    # -- health ----------------------------------------------------------------------

    def health(self) -> str:
        """``"SERVING"`` or ``"NOT_SERVING"`` (health needs no token)."""
        response = self._call(
            self._health.Check, health_pb2.HealthCheckRequest(service=SERVICE_NAME)
        )
        return str(health_pb2.HealthCheckResponse.ServingStatus.Name(response.status))

    def wait_ready(self, timeout: float = 10.0) -> None:
        """Block until the channel connects (e.g. right after starting a server)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout)

    # -- classrooms and students -----------------------------------------------------

    def create_classroom(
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
        return convert.classroom_from_proto(
            self._call(self._stub.CreateClassroom, request, retry=False)
        )

    def get_classroom(self, classroom_id: str) -> ClassroomInfo:
        request = pb.GetClassroomRequest(classroom_id=classroom_id)
        return convert.classroom_from_proto(self._call(self._stub.GetClassroom, request))

    def list_classrooms(self) -> list[ClassroomInfo]:
        response = self._call(self._stub.ListClassrooms, pb.ListClassroomsRequest())
        return [convert.classroom_from_proto(c) for c in response.classrooms]

    def delete_classroom(self, classroom_id: str) -> None:
        request = pb.DeleteClassroomRequest(classroom_id=classroom_id)
        self._call(self._stub.DeleteClassroom, request, retry=False)

    def add_student(
        self,
        classroom_id: str,
        student_id: str,
        algorithm: str,
        seed: int,
        hyperparameters: dict[str, Any] | None = None,
        prior_from: str | None = None,
        prior: dict[str, Any] | None = None,
    ) -> StudentInfo:
        """Add a student; IN/AGAIN need ``prior_from`` (a student id) or ``prior``."""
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
            request.prior.uploaded.CopyFrom(convert.prior_to_proto(prior))
        return convert.student_from_proto(self._call(self._stub.AddStudent, request, retry=False))

    def get_student(self, classroom_id: str, student_id: str) -> StudentInfo:
        request = pb.GetStudentRequest(classroom_id=classroom_id, student_id=student_id)
        return convert.student_from_proto(self._call(self._stub.GetStudent, request))

    # -- tasks and episodes ------------------------------------------------------------

    def sample_task(self, classroom_id: str, student_id: str) -> IssuedTask:
        """A new task; retries of this call (same request id) get the same task back."""
        request = pb.SampleTaskRequest(
            classroom_id=classroom_id, student_id=student_id, request_id=uuid.uuid4().hex
        )
        return convert.task_from_proto(self._call(self._stub.SampleTask, request))

    def report_episode(
        self,
        classroom_id: str,
        student_id: str,
        task_id: str,
        reward: float,
        next_task: bool = False,
        task: Sequence[float] | np.ndarray | None = None,
    ) -> ReportAck:
        """Report one episode; safe to retry (applied once per task id)."""
        request = pb.ReportEpisodeRequest(
            classroom_id=classroom_id,
            student_id=student_id,
            result=_result(task_id, reward, task),
            next_task=next_task,
        )
        return convert.report_ack_from_proto(self._call(self._stub.ReportEpisode, request))

    def episodes(
        self, classroom_id: str, student_id: str, stream_timeout: float = 3600.0
    ) -> EpisodeStream:
        """An episode stream (RunEpisodes) for a training loop; use it as a context manager."""
        return EpisodeStream(self, classroom_id, student_id, stream_timeout)

    # -- curriculum --------------------------------------------------------------------

    def curriculum(self, classroom_id: str, student_id: str, recent: int = 100) -> CurriculumView:
        request = pb.GetCurriculumStateRequest(
            classroom_id=classroom_id, student_id=student_id, recent_limit=recent
        )
        return convert.curriculum_from_proto(self._call(self._stub.GetCurriculumState, request))

    def export_prior(self, classroom_id: str, student_id: str) -> dict[str, Any]:
        """The student's C_raw/R_raw prior, as ``teacher.export_prior()`` returns it."""
        request = pb.ExportPriorRequest(classroom_id=classroom_id, student_id=student_id)
        return convert.prior_from_proto(self._call(self._stub.ExportPrior, request))

    def watch_curriculum(
        self, classroom_id: str, student_id: str, recent: int = 0, timeout: float = 3600.0
    ) -> Iterator[CurriculumView]:
        """The current curriculum, then one more on every refit or advance, until ``timeout``."""
        request = pb.WatchCurriculumRequest(
            classroom_id=classroom_id, student_id=student_id, recent_limit=recent
        )
        responses = self._stub.WatchCurriculum(request, timeout=timeout, metadata=self._metadata)
        try:
            for message in responses:
                yield convert.curriculum_from_proto(message)
        except grpc.RpcError as error:
            if error.code() == grpc.StatusCode.DEADLINE_EXCEEDED:
                return
            raise error_for(error.code(), error.details()) from None
        finally:
            responses.cancel()


def _result(
    task_id: str, reward: float, task: Sequence[float] | np.ndarray | None
) -> pb.EpisodeResult:
    values = [] if task is None else [float(x) for x in np.asarray(task).ravel()]
    return pb.EpisodeResult(task_id=task_id, reward=float(reward), task=values)


_END = object()


class _StreamEnded(Exception):
    """The server closed the episode stream without a status (treated as UNAVAILABLE)."""


class _SendFailed(_StreamEnded):
    """grpc.aio could not send a message and lost the call's status (see ``_exchange``)."""


class _ThreadedCall:
    """A RunEpisodes call on the blocking channel: grpc reads the requests from a queue
    in a thread of its own (used where an event loop already runs in this thread)."""

    def __init__(self, client: TeacherClient, timeout: float) -> None:
        self._requests: queue.SimpleQueue[Any] = queue.SimpleQueue()
        requests = self._requests

        def generate() -> Iterator[pb.RunEpisodesRequest]:
            while True:
                item = requests.get()
                if item is _END:
                    return
                yield item

        self._responses = client._stub.RunEpisodes(
            generate(), timeout=timeout, metadata=client._metadata
        )

    def exchange(self, request: pb.RunEpisodesRequest) -> pb.RunEpisodesResponse:
        self._requests.put(request)
        try:
            return next(self._responses)
        except StopIteration:
            raise _StreamEnded from None

    def cancel(self) -> None:
        self._requests.put(_END)
        self._responses.cancel()


class _LoopCall:
    """A RunEpisodes call on grpc's asyncio channel, driven one exchange at a time by
    this thread's private event loop: no request thread, no hand-off between threads of
    this process per message (about a quarter less client CPU per report)."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, channel: grpc.aio.Channel, client: TeacherClient
    ) -> None:
        self._loop = loop
        self._channel = channel
        self._client = client
        self._call: Any = None

    async def _start(self, timeout: float) -> None:
        stub = pb_grpc.TeacherServiceStub(self._channel)
        self._call = stub.RunEpisodes(timeout=timeout, metadata=self._client._metadata)

    async def _exchange(self, request: pb.RunEpisodesRequest) -> pb.RunEpisodesResponse:
        try:
            await self._call.write(request)
        except asyncio.InvalidStateError:
            pass  # the call had already ended: the read below raises its status
        except grpc.RpcError:
            # The message did not go out. grpc.aio then replaces the status the server
            # may be sending with its own INTERNAL one (so a refusal of the call, such as
            # UNAUTHENTICATED, would be lost); other codes are the real ones.
            if await self._call.code() == grpc.StatusCode.INTERNAL:
                raise _SendFailed from None
            raise
        response = await self._call.read()
        if response is grpc.aio.EOF:
            raise _StreamEnded
        return response

    def exchange(self, request: pb.RunEpisodesRequest) -> pb.RunEpisodesResponse:
        return self._loop.run_until_complete(self._exchange(request))

    def cancel(self) -> None:
        if self._call is not None:
            self._call.cancel()


_main_loop: asyncio.AbstractEventLoop | None = None
_main_loop_lock = threading.Lock()


def _private_loop() -> asyncio.AbstractEventLoop | None:
    """The event loop episode streams of the main thread run on, or None elsewhere.

    One per process, made on first use and never closed: grpc's poller hands late
    events of a finished call to the loop that made it, so a closed loop would make it
    log errors. Other threads (their number is unbounded, and a loop is three file
    descriptors) and a thread that already runs an event loop use the threaded call.
    """
    global _main_loop
    if threading.current_thread() is not threading.main_thread():
        return None
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        pass
    else:
        return None
    with _main_loop_lock:
        if _main_loop is None or _main_loop.is_closed():
            _main_loop = asyncio.new_event_loop()
        return _main_loop


class EpisodeStream:
    """One student's RunEpisodes stream: ``first()``, then ``report()`` per episode.

    The stream lives at most ``stream_timeout`` seconds (its deadline); when it breaks
    (UNAVAILABLE, or that deadline) :meth:`report` reopens it and re-sends the report,
    which the server applies once and answers with the same next task.

    It runs on grpc's asyncio channel with an event loop of its own (one per stream,
    driven by the calling thread), or, when the calling thread already runs an event
    loop (a notebook), on the blocking channel with a request thread.
    """

    def __init__(
        self, client: TeacherClient, classroom_id: str, student_id: str, stream_timeout: float
    ) -> None:
        self.client = client
        self.classroom_id = classroom_id
        self.student_id = student_id
        self.stream_timeout = stream_timeout
        self.last: pb.RunEpisodesResponse | None = None
        """The latest response: ``duplicate``, ``episodes``, ``curriculum_changed``."""
        self._call: _ThreadedCall | _LoopCall | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._channel: grpc.aio.Channel | None = None

    def __enter__(self) -> EpisodeStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the call (and close the stream's asyncio channel)."""
        self._end_call()
        loop, channel = self._loop, self._channel
        self._loop, self._channel = None, None
        if loop is not None and channel is not None:
            loop.run_until_complete(channel.close())

    def _end_call(self) -> None:
        if self._call is not None:
            self._call.cancel()
        self._call = None

    def _new_call(self) -> _ThreadedCall | _LoopCall:
        if self._loop is None:
            loop = _private_loop()
            if loop is None:
                return _ThreadedCall(self.client, self.stream_timeout)

            async def make_channel() -> grpc.aio.Channel:
                return self.client._aio_channel()

            self._channel = loop.run_until_complete(make_channel())
            self._loop = loop
        assert self._channel is not None
        call = _LoopCall(self._loop, self._channel, self.client)
        self._loop.run_until_complete(call._start(self.stream_timeout))
        return call

    def _open(self, first_task: bool) -> pb.RunEpisodesResponse:
        self._end_call()
        opening = pb.RunEpisodesRequest(
            open=pb.RunEpisodesRequest.Open(
                classroom_id=self.classroom_id, student_id=self.student_id, first_task=first_task
            )
        )
        self._call = self._new_call()
        try:
            return self._call.exchange(opening)
        except _SendFailed:
            # Refused before the opening went out: open this call on the blocking channel
            # instead, which reports the server's reason (or connects after all).
            self._end_call()
            self._call = _ThreadedCall(self.client, self.stream_timeout)
            return self._call.exchange(opening)

    def _with_retries(self, step: Callable[[], pb.RunEpisodesResponse]) -> IssuedTask:
        delay = self.client.backoff_s
        for attempt in range(self.client.retries):
            try:
                self.last = step()
                return convert.task_from_proto(self.last.task)
            except (grpc.RpcError, _StreamEnded) as error:
                self._end_call()
                if isinstance(error, _StreamEnded):
                    code, details = grpc.StatusCode.UNAVAILABLE, "the episode stream ended"
                else:
                    code, details = error.code(), error.details()
                retryable = code in (*_RETRYABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
                if retryable and attempt + 1 < self.client.retries:
                    time.sleep(delay)
                    delay = min(2.0, delay * 2)
                    continue
                raise error_for(code, details) from None
        raise AssertionError("unreachable")

    def first(self) -> IssuedTask:
        """Open the stream and get the first task."""
        return self._with_retries(lambda: self._open(first_task=True))

    def report(
        self, task_id: str, reward: float, task: Sequence[float] | np.ndarray | None = None
    ) -> IssuedTask:
        """Report the episode of ``task_id`` and get the next task."""
        request = pb.RunEpisodesRequest(result=_result(task_id, reward, task))

        def step() -> pb.RunEpisodesResponse:
            if self._call is None:
                self._open(first_task=False)
            assert self._call is not None
            return self._call.exchange(request)

        return self._with_retries(step)
