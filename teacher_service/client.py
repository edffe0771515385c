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

import queue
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
        if tls is False:
            self._channel = grpc.insecure_channel(address, options=options)
        else:
            roots = None
            if isinstance(tls, bytes):
                roots = tls
            elif isinstance(tls, str | Path):
                roots = Path(tls).read_bytes()
            credentials = grpc.ssl_channel_credentials(root_certificates=roots)
            self._channel = grpc.secure_channel(address, credentials, options=options)
        self._metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {token}"),) if token else ()
        )
        self._stub = pb_grpc.TeacherServiceStub(self._channel)
        self._health = health_pb2_grpc.HealthStub(self._channel)

    # -- plumbing ------------------------------------------------------------------------

    def close(self) -> None:
        self._channel.close()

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


class EpisodeStream:
    """One student's RunEpisodes stream: ``first()``, then ``report()`` per episode.

    The stream lives at most ``stream_timeout`` seconds (its deadline); when it breaks
    (UNAVAILABLE, or that deadline) :meth:`report` reopens it and re-sends the report,
    which the server applies once and answers with the same next task.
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
        self._requests: queue.SimpleQueue[Any] | None = None
        self._responses: Any = None

    def __enter__(self) -> EpisodeStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._requests is not None:
            self._requests.put(_END)
            self._responses.cancel()
        self._requests, self._responses = None, None

    def _open(self, first_task: bool) -> pb.RunEpisodesResponse:
        self.close()
        requests: queue.SimpleQueue[Any] = queue.SimpleQueue()

        def generate() -> Iterator[pb.RunEpisodesRequest]:
            while True:
                item = requests.get()
                if item is _END:
                    return
                yield item

        requests.put(
            pb.RunEpisodesRequest(
                open=pb.RunEpisodesRequest.Open(
                    classroom_id=self.classroom_id,
                    student_id=self.student_id,
                    first_task=first_task,
                )
            )
        )
        self._requests = requests
        self._responses = self.client._stub.RunEpisodes(
            generate(), timeout=self.stream_timeout, metadata=self.client._metadata
        )
        return self._receive()

    def _receive(self) -> pb.RunEpisodesResponse:
        try:
            return next(self._responses)
        except StopIteration:
            raise _StreamEnded from None

    def _with_retries(self, step: Callable[[], pb.RunEpisodesResponse]) -> IssuedTask:
        delay = self.client.backoff_s
        for attempt in range(self.client.retries):
            try:
                self.last = step()
                return convert.task_from_proto(self.last.task)
            except (grpc.RpcError, _StreamEnded) as error:
                self.close()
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
            if self._requests is None:
                self._open(first_task=False)
            assert self._requests is not None
            self._requests.put(request)
            return self._receive()

        return self._with_retries(step)
