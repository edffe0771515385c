"""The teacher service process: gRPC server, health, reflection, auth, TLS, shutdown.

>>> server, port = create_server("127.0.0.1:0", db=":memory:")
>>> server.start()
>>> ...
>>> server.stop()

The server is grpc's asyncio server, running its event loop on a thread of its own, so
that callers (``classroom serve``, the orchestrator, tests) use it like a blocking
object. One event loop serves every stream: the sync server's thread per stream cost
several GIL hand-offs per message (measured in ``benchmarks/teacher_service_load.py``).
Blocking work (most unary calls, reports that refit) runs on a thread pool; see
:mod:`teacher_service.servicer`.

Requests are parsed here rather than by grpc's deserializer, so that a malformed message
is answered with INVALID_ARGUMENT (grpc would say INTERNAL), and every exception that
escapes the servicer goes through :func:`teacher_service.errors.status_for`.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
from collections.abc import AsyncIterator, Callable, Coroutine
from concurrent import futures
from functools import partial
from typing import Any, TypeVar

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from teacher_service.api import SERVICE_NAME
from teacher_service.api import teacher_pb2 as pb
from teacher_service.auth import BearerTokenInterceptor
from teacher_service.errors import status_for
from teacher_service.offload import RefitPool
from teacher_service.registry import Limits, Registry
from teacher_service.servicer import ASYNC_METHODS, EpisodeServicer, TeacherServicer, in_thread
from teacher_service.store import Store

__all__ = ["DEFAULT_MAX_MESSAGE_BYTES", "TeacherServer", "create_server"]

DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
SLOW_STEP_THREADS = 32
"""Threads for the reports that refit or snapshot (each waits for a refit worker)."""
CALL_THREADS = 16
"""Threads for the other blocking calls (unary methods, curriculum reads)."""
log = logging.getLogger("teacher_service")
T = TypeVar("T")


class _LoopThread:
    """An asyncio event loop running forever on a daemon thread."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, name="teacher-loop", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def call(self, coroutine: Coroutine[Any, Any, T], timeout: float | None = None) -> T:
        """Run ``coroutine`` on the loop and wait for its result."""
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join()
        self.loop.close()


class TeacherServer:
    """A running (or ready) teacher service; :meth:`stop` persists and shuts it down."""

    def __init__(
        self,
        loop: _LoopThread,
        grpc_server: grpc.aio.Server,
        registry: Registry,
        health_servicer: Any,
        executors: list[futures.ThreadPoolExecutor],
        stopping: threading.Event,
        episodes: EpisodeServicer,
    ) -> None:
        self._loop = loop
        self._episodes = episodes
        self.grpc_server = grpc_server
        self.registry = registry
        self.health = health_servicer
        self._executors = executors
        self._stopping = stopping
        self._stopped = threading.Event()

    def start(self) -> None:
        self._loop.call(self.grpc_server.start())
        self._loop.call(self._set_health(health_pb2.HealthCheckResponse.SERVING))
        # Students of a reopened database not used yet load in the background.
        threading.Thread(
            target=self.registry.preload, args=(False,), name="teacher-preload", daemon=True
        ).start()

    async def _end_idle_streams(self) -> None:
        self._episodes.end_idle_streams()

    async def _set_health(self, status: Any) -> None:
        for name in ("", SERVICE_NAME):
            await self.health.set(name, status)

    def stop(self, grace: float | None = 5.0) -> None:
        """NOT_SERVING, refuse new calls, let running ones finish, commit, close the store."""
        if self._stopped.is_set():
            return
        self._loop.call(self._set_health(health_pb2.HealthCheckResponse.NOT_SERVING))
        self._stopping.set()  # streams end at their next message or poll
        self._loop.call(self._end_idle_streams())
        self._loop.call(self.grpc_server.stop(grace))
        for executor in self._executors:
            executor.shutdown(wait=True)
        self.registry.close()
        self._loop.close()
        self._stopped.set()

    def wait_for_termination(self, timeout: float | None = None) -> bool:
        return self._stopped.wait(timeout)


def create_server(
    address: str = "127.0.0.1:50051",
    *,
    db: str = ":memory:",
    sync: str = "normal",
    registry: Registry | None = None,
    limits: Limits | None = None,
    token: str | None = None,
    tls_cert: bytes | None = None,
    tls_key: bytes | None = None,
    max_workers: int = 512,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    refit_workers: int = 0,
) -> tuple[TeacherServer, int]:
    """Build the service on ``address`` (port 0 picks a free one); returns it and its port.

    ``db`` is an SQLite path (or ``":memory:"``); an existing file is reloaded, each
    student continuing exactly where its last acknowledged request left it. ``token``
    makes every call but health require ``authorization: Bearer <token>``; ``tls_cert``
    and ``tls_key`` (PEM bytes) serve TLS. At most ``max_workers`` calls run at once;
    calls beyond that many are refused with RESOURCE_EXHAUSTED. With ``refit_workers`` >
    0, ALP-GMM refits run in that many worker processes (:mod:`teacher_service.offload`)
    instead of holding the server's GIL.
    """
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("TLS needs both a certificate and its private key")
    if registry is None:
        pool = RefitPool(refit_workers) if refit_workers > 0 else None
        # Lazy: answer at once after a restart; start() loads the rest in the background.
        registry = Registry(Store(db, sync=sync), limits, refit_pool=pool, lazy=True)
    registry.store.start_committer()  # acknowledgements await commits, nobody leads them
    stopping = threading.Event()
    slow_steps = futures.ThreadPoolExecutor(SLOW_STEP_THREADS, thread_name_prefix="teacher-slow")
    calls = futures.ThreadPoolExecutor(CALL_THREADS, thread_name_prefix="teacher-call")
    executors = [slow_steps, calls]
    loop = _LoopThread()
    episodes = EpisodeServicer(registry, slow_steps, calls, stopping)
    try:
        grpc_server, health_servicer, port = loop.call(
            _build(
                address,
                TeacherServicer(registry),
                episodes,
                calls,
                token,
                tls_cert,
                tls_key,
                max_workers,
                max_message_bytes,
            )
        )
    except BaseException:
        _release(loop, executors, registry)
        raise
    if port == 0:
        _release(loop, executors, registry)
        raise ValueError(f"cannot listen on {address!r} (address in use or invalid)")
    server = TeacherServer(
        loop, grpc_server, registry, health_servicer, executors, stopping, episodes
    )
    return server, port


def _release(
    loop: _LoopThread, executors: list[futures.ThreadPoolExecutor], registry: Registry
) -> None:
    loop.close()
    for executor in executors:
        executor.shutdown()
    registry.close()


async def _build(
    address: str,
    servicer: TeacherServicer,
    episodes: EpisodeServicer,
    calls: futures.Executor,
    token: str | None,
    tls_cert: bytes | None,
    tls_key: bytes | None,
    max_workers: int,
    max_message_bytes: int,
) -> tuple[grpc.aio.Server, Any, int]:
    """Create the asyncio server on the running loop (grpc.aio binds it to that loop)."""
    interceptors = [BearerTokenInterceptor(token)] if token else []
    grpc_server = grpc.aio.server(
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.so_reuseport", 0),
        ],
        maximum_concurrent_rpcs=max_workers,
    )
    grpc_server.add_generic_rpc_handlers((_generic_handler(servicer, episodes, calls),))
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, grpc_server)
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), grpc_server
    )
    try:
        if tls_cert is not None and tls_key is not None:
            credentials = grpc.ssl_server_credentials([(tls_key, tls_cert)])
            port = grpc_server.add_secure_port(address, credentials)
        else:
            port = grpc_server.add_insecure_port(address)
    except RuntimeError:  # grpc.aio raises where the sync server returned 0
        port = 0
    return grpc_server, health_servicer, port


# -- one handler per method, with parsing and error mapping ------------------------------


def _generic_handler(
    servicer: TeacherServicer, episodes: EpisodeServicer, calls: futures.Executor
) -> grpc.GenericRpcHandler:
    """Every method of the proto: the coroutines of ``episodes``, the rest of ``servicer``
    run on the ``calls`` thread pool."""
    service = pb.DESCRIPTOR.services_by_name["TeacherService"]
    handlers = {}
    for method in service.methods:
        request_class = getattr(pb, method.input_type.name)
        if method.name in ASYNC_METHODS:
            behaviour = getattr(episodes, method.name)
        else:
            behaviour = partial(in_thread, calls, getattr(servicer, method.name))
        handlers[method.name] = _method_handler(
            method.name,
            behaviour,
            request_class,
            method.client_streaming,
            method.server_streaming,
        )
    return grpc.method_handlers_generic_handler(SERVICE_NAME, handlers)


def _parse(request_class: type, raw: bytes, name: str) -> Any:
    message = request_class()
    try:
        message.ParseFromString(raw)
    except (DecodeError, RuntimeError, ValueError) as error:
        raise ValueError(f"malformed {request_class.__name__} for {name}: {error}") from None
    return message


async def _abort(context: grpc.aio.ServicerContext, name: str, error: BaseException) -> None:
    code, message = status_for(error)
    if code == grpc.StatusCode.INTERNAL:
        log.error("%s failed", name, exc_info=(type(error), error, error.__traceback__))
    await context.abort(code, message)


def _method_handler(
    name: str,
    behaviour: Callable[..., Any],
    request_class: type,
    client_streaming: bool,
    server_streaming: bool,
) -> grpc.RpcMethodHandler:
    async def requests(raw_iterator: AsyncIterator[bytes]) -> AsyncIterator[Any]:
        async for raw in raw_iterator:
            yield _parse(request_class, raw, name)

    def request_of(raw: Any) -> Any:
        return requests(raw) if client_streaming else _parse(request_class, raw, name)

    serialize = _serialize
    if server_streaming:

        async def streaming(raw: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
            try:
                async for response in behaviour(request_of(raw), context):
                    yield response
            except grpc.aio.AbortError:
                raise
            except Exception as error:
                await _abort(context, name, error)

        make = (
            grpc.stream_stream_rpc_method_handler
            if client_streaming
            else grpc.unary_stream_rpc_method_handler
        )
        return make(streaming, request_deserializer=None, response_serializer=serialize)

    async def unary(raw: Any, context: grpc.aio.ServicerContext) -> Any:
        try:
            return await behaviour(request_of(raw), context)
        except grpc.aio.AbortError:
            raise
        except Exception as error:
            await _abort(context, name, error)

    make = (
        grpc.stream_unary_rpc_method_handler
        if client_streaming
        else grpc.unary_unary_rpc_method_handler
    )
    return make(unary, request_deserializer=None, response_serializer=serialize)


def _serialize(message: Any) -> bytes:
    return bytes(message.SerializeToString())


if __name__ == "__main__":  # pragma: no cover - use `classroom serve`
    sys.exit("run the teacher service with: classroom serve --db PATH")
