"""The teacher service process: gRPC server, health, reflection, auth, TLS, shutdown.

>>> server, port = create_server("127.0.0.1:0", db=":memory:")
>>> server.start()
>>> ...
>>> server.stop()

Requests are parsed here rather than by grpc's deserializer, so that a malformed message
is answered with INVALID_ARGUMENT (grpc would say INTERNAL), and every exception that
escapes the servicer goes through :func:`teacher_service.errors.status_for`.
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent import futures
from typing import Any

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
from teacher_service.servicer import TeacherServicer
from teacher_service.store import Store

__all__ = ["DEFAULT_MAX_MESSAGE_BYTES", "TeacherServer", "create_server"]

DEFAULT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
log = logging.getLogger("teacher_service")


class TeacherServer:
    """A running (or ready) teacher service; :meth:`stop` persists and shuts it down."""

    def __init__(
        self,
        grpc_server: grpc.Server,
        registry: Registry,
        health_servicer: health.HealthServicer,
        stopping: threading.Event,
    ) -> None:
        self.grpc_server = grpc_server
        self.registry = registry
        self.health = health_servicer
        self._stopping = stopping
        self._stopped = threading.Event()

    def start(self) -> None:
        self.grpc_server.start()
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)

    def stop(self, grace: float | None = 5.0) -> None:
        """NOT_SERVING, refuse new calls, let running ones finish, commit, close the store."""
        if self._stopped.is_set():
            return
        for name in ("", SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        self._stopping.set()
        self.grpc_server.stop(grace).wait()
        self.registry.close()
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
    and ``tls_key`` (PEM bytes) serve TLS. Each stream holds one of ``max_workers``
    threads; calls beyond that many are refused with RESOURCE_EXHAUSTED. With
    ``refit_workers`` > 0, ALP-GMM refits run in that many worker processes
    (:mod:`teacher_service.offload`) instead of holding the server's GIL.
    """
    if (tls_cert is None) != (tls_key is None):
        raise ValueError("TLS needs both a certificate and its private key")
    if registry is None:
        pool = RefitPool(refit_workers) if refit_workers > 0 else None
        registry = Registry(Store(db, sync=sync), limits, refit_pool=pool)
    stopping = threading.Event()
    servicer = TeacherServicer(registry, stopping)
    interceptors = [BearerTokenInterceptor(token)] if token else []
    grpc_server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="teacher-rpc"),
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.so_reuseport", 0),
        ],
        maximum_concurrent_rpcs=max_workers,
    )
    grpc_server.add_generic_rpc_handlers((_generic_handler(servicer),))
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, grpc_server)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), grpc_server
    )
    if tls_cert is not None and tls_key is not None:
        credentials = grpc.ssl_server_credentials([(tls_key, tls_cert)])
        port = grpc_server.add_secure_port(address, credentials)
    else:
        port = grpc_server.add_insecure_port(address)
    if port == 0:
        registry.close()
        raise ValueError(f"cannot listen on {address!r} (address in use or invalid)")
    return TeacherServer(grpc_server, registry, health_servicer, stopping), port


# -- one handler per method, with parsing and error mapping ------------------------------


def _generic_handler(servicer: TeacherServicer) -> grpc.GenericRpcHandler:
    service = pb.DESCRIPTOR.services_by_name["TeacherService"]
    handlers = {}
    for method in service.methods:
        request_class = getattr(pb, method.input_type.name)
        behaviour = getattr(servicer, method.name)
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


def _abort(context: grpc.ServicerContext, name: str, error: BaseException) -> None:
    code, message = status_for(error)
    if code == grpc.StatusCode.INTERNAL:
        log.error("%s failed", name, exc_info=(type(error), error, error.__traceback__))
    context.abort(code, message)


def _method_handler(
    name: str,
    behaviour: Callable[..., Any],
    request_class: type,
    client_streaming: bool,
    server_streaming: bool,
) -> grpc.RpcMethodHandler:
    def requests(raw_iterator: Iterator[bytes]) -> Iterator[Any]:
        for raw in raw_iterator:
            yield _parse(request_class, raw, name)

    def request_of(raw: Any) -> Any:
        return requests(raw) if client_streaming else _parse(request_class, raw, name)

    serialize = _serialize
    if server_streaming:

        def streaming(raw: Any, context: grpc.ServicerContext) -> Iterator[Any]:
            try:
                yield from behaviour(request_of(raw), context)
            except grpc.RpcError:
                return  # the client cancelled or went away while we read its stream
            except Exception as error:
                _abort(context, name, error)

        make = (
            grpc.stream_stream_rpc_method_handler
            if client_streaming
            else grpc.unary_stream_rpc_method_handler
        )
        return make(streaming, request_deserializer=None, response_serializer=serialize)

    def unary(raw: Any, context: grpc.ServicerContext) -> Any:
        try:
            return behaviour(request_of(raw), context)
        except Exception as error:
            _abort(context, name, error)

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
