"""``TeacherClient``: the typed, blocking Python client of the teacher service.

>>> with TeacherClient("127.0.0.1:50051") as client:
...     client.create_classroom("walker", low=[0, 0], high=[3, 6], names=["height", "spacing"])
...     client.add_student("walker", "s0", "alp-gmm", seed=1)
...     with client.episodes("walker", "s0") as stream:
...         task = stream.first()
...         for _ in range(1000):
...             reward = run_episode(task.values)
...             task = stream.report(task.task_id, reward)

A thin facade over :class:`~teacher_service.client.aio.AsyncTeacherClient`, the client's
one implementation: each method here is one typed line (``create_classroom =
_blocking(AsyncTeacherClient.create_classroom)``) that runs the asyncio method to its end
and has its parameters and docstring; :class:`EpisodeStream` drives an
:class:`~teacher_service.client.aio.AsyncEpisodeStream` the same way, and
:meth:`TeacherClient.watch_curriculum` steps through the asyncio generator. Deadlines,
retries (unary calls by gRPC's retry policy, the episode stream by reopening it and
re-sending what it had not seen answered) and errors (the domain exceptions of
:mod:`teacher_service.errors`, ``ValueError`` for INVALID_ARGUMENT) are the asyncio
client's.

Where the coroutines run: in the main thread, when no event loop runs there, on the
process's private event loop, driven by the calling thread itself (``run_until_complete``:
no hand-off between threads per call, the training loop's hot path); in any other thread,
or in a thread that already runs an event loop (a notebook), on one shared loop thread
("teacher-client"). grpc.aio channels belong to the loop that made them, so a client keeps
one :class:`AsyncTeacherClient` (one channel) per loop it is used on; a child process
(after a fork) opens its own.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import os
import threading
from collections.abc import AsyncIterator, Callable, Coroutine, Iterator
from typing import Any, Concatenate, ParamSpec, TypeVar

import grpc

from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.client import calls
from teacher_service.client.aio import AsyncEpisodeStream, AsyncTeacherClient
from teacher_service.client.channel import ConfiguredClient
from teacher_service.loop_thread import LoopThread

__all__ = ["EpisodeStream", "TeacherClient", "ValuesNeededError"]

ValuesNeededError = calls.ValuesNeededError

P = ParamSpec("P")
R = TypeVar("R")
T = TypeVar("T")

# -- where the coroutines run ----------------------------------------------------------

_lock = threading.Lock()
_main_loop: asyncio.AbstractEventLoop | None = None
_main_loop_pid = 0
_shared: LoopThread | None = None
_shared_pid = 0
_left_in_parent: list[object] = []
"""What a forked child inherited and must neither use nor close (the parent's loops'
channels): kept referenced, so that no destructor touches the parent's connections."""


def _private_loop() -> asyncio.AbstractEventLoop | None:
    """The event loop the main thread's calls run on, or None elsewhere.

    One per process, made on first use and never closed: grpc's poller hands late
    events of a finished call to the loop that made it, so a closed loop would make it
    log errors. Other threads (their number is unbounded, and a loop is three file
    descriptors) and a thread that already runs an event loop use the shared loop thread.
    """
    global _main_loop, _main_loop_pid
    if threading.current_thread() is not threading.main_thread():
        return None
    if asyncio._get_running_loop() is not None:
        return None
    loop = _main_loop
    if loop is not None and _main_loop_pid == os.getpid():
        return loop
    with _lock:
        if _main_loop is None or _main_loop_pid != os.getpid():
            if _main_loop is not None:
                _left_in_parent.append(_main_loop)
            _main_loop, _main_loop_pid = asyncio.new_event_loop(), os.getpid()
        return _main_loop


def _shared_thread() -> LoopThread:
    """The loop thread of the calls made elsewhere than :func:`_private_loop`'s."""
    global _shared, _shared_pid
    with _lock:
        if _shared is None or _shared_pid != os.getpid():
            if _shared is not None:
                _left_in_parent.append(_shared)  # its thread did not survive the fork
            _shared, _shared_pid = LoopThread(name="teacher-client"), os.getpid()
        return _shared


def _loop_here() -> tuple[asyncio.AbstractEventLoop, bool]:
    """The loop the calling thread's calls run on, and whether this thread drives it."""
    loop = _private_loop()
    if loop is not None:
        return loop, True
    shared = _shared_thread()
    if threading.current_thread() is shared.thread:
        raise RuntimeError(
            "a blocking TeacherClient call on the client's own loop thread (from a value_fn?) "
            "would wait for itself: use AsyncTeacherClient there"
        )
    return shared.loop, False


def _run_on(loop: asyncio.AbstractEventLoop, own: bool, coroutine: Coroutine[Any, Any, R]) -> R:
    """Run ``coroutine`` on ``loop`` (this thread's own, or the loop thread) to its end."""
    if own:
        return loop.run_until_complete(coroutine)
    return asyncio.run_coroutine_threadsafe(coroutine, loop).result()


_FINISH_WAIT_S = 10.0


def _finish_on(loop: asyncio.AbstractEventLoop, coroutine: Coroutine[Any, Any, None]) -> None:
    """Run ``coroutine`` (a clean-up) on ``loop`` from whichever thread this is: at once
    where this thread can wait for it, else the next time that loop runs."""
    if loop.is_closed():
        coroutine.close()
    elif loop.is_running():
        if asyncio._get_running_loop() is loop:
            loop.create_task(coroutine)
            return
        done = asyncio.run_coroutine_threadsafe(coroutine, loop)
        try:
            # The main thread's loop may stop before it gets to it: then it runs there later.
            done.result(timeout=_FINISH_WAIT_S)
        except concurrent.futures.TimeoutError:
            pass
    elif _private_loop() is loop:
        loop.run_until_complete(coroutine)
    else:
        loop.call_soon_threadsafe(loop.create_task, coroutine)


# -- the facades -----------------------------------------------------------------------


def _blocking(
    method: Callable[Concatenate[AsyncTeacherClient, P], Coroutine[Any, Any, R]],
) -> Callable[Concatenate[TeacherClient, P], R]:
    """``method`` of :class:`AsyncTeacherClient` as a blocking method of
    :class:`TeacherClient`: the same parameters and docstring (``__wrapped__``)."""

    @functools.wraps(method)
    def blocking(self: TeacherClient, /, *args: P.args, **kwargs: P.kwargs) -> R:
        return self._run(lambda client: method(client, *args, **kwargs))

    return blocking


def _blocking_iterator(
    method: Callable[Concatenate[AsyncTeacherClient, P], AsyncIterator[T]],
) -> Callable[Concatenate[TeacherClient, P], Iterator[T]]:
    """An async generator method of :class:`AsyncTeacherClient` as an iterator: each
    ``next`` runs one step of it; closing the iterator closes it (which ends its call)."""

    @functools.wraps(method)
    def blocking(self: TeacherClient, /, *args: P.args, **kwargs: P.kwargs) -> Iterator[T]:
        loop, own, client = self._here()
        return _steps(loop, own, method(client, *args, **kwargs))

    return blocking


def _steps(loop: asyncio.AbstractEventLoop, own: bool, source: AsyncIterator[T]) -> Iterator[T]:
    async def step() -> T:
        return await anext(source)

    async def close() -> None:
        aclose = getattr(source, "aclose", None)
        if aclose is not None:
            await aclose()

    try:
        while True:
            try:
                item = _run_on(loop, own, step())
            except StopAsyncIteration:
                return
            yield item
    finally:
        _finish_on(loop, close())


def _blocking_stream(
    method: Callable[Concatenate[AsyncEpisodeStream, P], Coroutine[Any, Any, R]],
) -> Callable[Concatenate[EpisodeStream, P], R]:
    """:func:`_blocking` for the methods of :class:`EpisodeStream`."""

    @functools.wraps(method)
    def blocking(self: EpisodeStream, /, *args: P.args, **kwargs: P.kwargs) -> R:
        return self._run(lambda stream: method(stream, *args, **kwargs))

    return blocking


class TeacherClient(ConfiguredClient):
    """A connection to one teacher service.

    Args:
        address: ``host:port``.
        token: bearer token, when the server runs with ``--token-file``.
        tls: False (plaintext), True (TLS with the system's roots), or the PEM root
            certificate (bytes, or a path) that signed the server's certificate.
        timeout: deadline of every unary call, in seconds (all its attempts included).
        retries: attempts on UNAVAILABLE. Unary calls that are safe to repeat are retried
            by the channel's gRPC retry policy, which caps them at 5; the episode stream
            reconnects up to ``retries`` times. To ride out a longer outage (a restart),
            wrap calls in :func:`teacher_service.retry.retry` with a deadline.
        backoff_s: the first back-off; it doubles up to 2 s.

    A client pickles as its configuration: unpickled (in another process), it opens a
    connection of its own. Its methods are :class:`AsyncTeacherClient`'s, run to their end
    (see the module's docstring for where); it may be used from any thread (an
    :class:`EpisodeStream`, one thread at a time).
    """

    def _connections(self) -> None:
        self.pid = os.getpid()
        """The process whose connections the client holds: gRPC channels do not survive a
        fork, so a client used in a child process opens its own (and this becomes its pid)."""
        self._clients: dict[asyncio.AbstractEventLoop, AsyncTeacherClient] = {}
        """The asyncio client (and its channel) of each event loop this one was used on."""
        self._lock = threading.Lock()

    # -- plumbing ------------------------------------------------------------------------

    def _here(self) -> tuple[asyncio.AbstractEventLoop, bool, AsyncTeacherClient]:
        """The calling thread's loop, whether it drives it, and the client of that loop."""
        loop, own = _loop_here()
        client = self._clients.get(loop)
        if client is None:
            # The loops are per process, so a child after a fork always lands here.
            with self._lock:
                if self.pid != os.getpid():
                    _left_in_parent.append(self._clients)
                    self._clients, self.pid = {}, os.getpid()
                client = self._clients.get(loop)
                if client is None:
                    client = self._clients[loop] = AsyncTeacherClient.from_config(self.config)
        return loop, own, client

    def _run(self, work: Callable[[AsyncTeacherClient], Coroutine[Any, Any, R]]) -> R:
        """``work(client)`` run to its end, ``client`` the asyncio client of this thread's
        loop."""
        loop, own, client = self._here()
        return _run_on(loop, own, work(client))

    @functools.cached_property
    def _channel(self) -> grpc.Channel:
        """A blocking channel of the client's configuration, made on first use: raw access
        to the service's protocol, for tests and tools that send hand-made messages (the
        client's own calls do not use it)."""
        return self.config.channel()

    @functools.cached_property
    def _stub(self) -> pb_grpc.TeacherServiceStub:
        """The blocking TeacherService stub on :attr:`_channel`."""
        return pb_grpc.TeacherServiceStub(self._channel)

    def close(self) -> None:
        """Close the client's channels (a later call opens another)."""
        raw = self.__dict__.pop("_channel", None)
        self.__dict__.pop("_stub", None)
        with self._lock:
            clients, self._clients = self._clients, {}
            if self.pid != os.getpid():
                _left_in_parent.append((clients, raw))  # the parent's, to leave alone
                return
        if raw is not None:
            raw.close()
        for loop, client in clients.items():
            _finish_on(loop, client.close())

    def __enter__(self) -> TeacherClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the calls: AsyncTeacherClient's, blocking ---------------------------------------

    health = _blocking(AsyncTeacherClient.health)
    wait_ready = _blocking(AsyncTeacherClient.wait_ready)

    create_classroom = _blocking(AsyncTeacherClient.create_classroom)
    get_classroom = _blocking(AsyncTeacherClient.get_classroom)
    list_classrooms = _blocking(AsyncTeacherClient.list_classrooms)
    delete_classroom = _blocking(AsyncTeacherClient.delete_classroom)
    add_student = _blocking(AsyncTeacherClient.add_student)
    get_student = _blocking(AsyncTeacherClient.get_student)

    assessment_plan = _blocking(AsyncTeacherClient.assessment_plan)
    report_assessment = _blocking(AsyncTeacherClient.report_assessment)
    add_to_pool = _blocking(AsyncTeacherClient.add_to_pool)
    pool = _blocking(AsyncTeacherClient.pool)

    sample_task = _blocking(AsyncTeacherClient.sample_task)
    report_episode = _blocking(AsyncTeacherClient.report_episode)

    curriculum = _blocking(AsyncTeacherClient.curriculum)
    export_prior = _blocking(AsyncTeacherClient.export_prior)
    watch_curriculum = _blocking_iterator(AsyncTeacherClient.watch_curriculum)

    def episodes(
        self,
        classroom_id: str,
        student_id: str,
        stream_timeout: float = 3600.0,
        value_fn: calls.ValueFunction | None = None,
    ) -> EpisodeStream:
        """An episode stream (RunEpisodes) for a training loop; use it as a context manager.
        ``value_fn``: the student's value estimates, for a teacher that asks for them
        (see :meth:`report_episode`)."""
        return EpisodeStream(self, classroom_id, student_id, stream_timeout, value_fn)


async def _closing(stream: AsyncEpisodeStream) -> None:
    stream.close()


class EpisodeStream:
    """One student's RunEpisodes stream: ``first()``, then ``report()`` per episode (or
    ``report_many()`` for several at once).

    The stream lives at most ``stream_timeout`` seconds (its deadline); when it breaks
    (UNAVAILABLE, or that deadline) :meth:`report` reopens it and re-sends the report
    (:meth:`report_many`: the episodes not yet answered), which the server applies once
    and answers with the same next task. One stream serves one thread at a time (its
    reports are one exchange after another); give each thread its own.

    It drives an :class:`~teacher_service.client.aio.AsyncEpisodeStream` on the calling
    thread's loop (see the module's docstring): in the main thread, each report runs on
    the private loop in that thread, no other thread involved.
    """

    def __init__(
        self,
        client: TeacherClient,
        classroom_id: str,
        student_id: str,
        stream_timeout: float,
        value_fn: calls.ValueFunction | None = None,
    ) -> None:
        self.client = client
        self.classroom_id = classroom_id
        self.student_id = student_id
        self.stream_timeout = stream_timeout
        self._loop, _, own_client = client._here()
        self._stream = AsyncEpisodeStream(
            own_client, classroom_id, student_id, stream_timeout, value_fn
        )

    @property
    def value_fn(self) -> calls.ValueFunction | None:
        """Answers the service's value requests (see :meth:`TeacherClient.report_episode`);
        a plain function (it runs on the stream's loop)."""
        return self._stream.value_fn

    @value_fn.setter
    def value_fn(self, value_fn: calls.ValueFunction | None) -> None:
        self._stream.value_fn = value_fn

    @property
    def last(self) -> pb.RunEpisodesResponse | None:
        """The latest response: ``duplicate``, ``episodes``, ``curriculum_changed``."""
        return self._stream.last

    def _run(self, work: Callable[[AsyncEpisodeStream], Coroutine[Any, Any, R]]) -> R:
        loop, own, client = self.client._here()
        if client is not self._stream.client:
            # Used from another loop than before (another thread): go on there.
            old = self._stream
            _finish_on(self._loop, _closing(old))
            self._stream = AsyncEpisodeStream(
                client, self.classroom_id, self.student_id, self.stream_timeout, old.value_fn
            )
            self._stream.last, self._loop = old.last, loop
        return _run_on(loop, own, work(self._stream))

    first = _blocking_stream(AsyncEpisodeStream.first)
    report = _blocking_stream(AsyncEpisodeStream.report)
    report_many = _blocking_stream(AsyncEpisodeStream.report_many)

    def close(self) -> None:
        """End the call (the next report opens another)."""
        _finish_on(self._loop, _closing(self._stream))

    def __enter__(self) -> EpisodeStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
