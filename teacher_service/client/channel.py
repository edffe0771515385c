"""How the clients connect: channel options, credentials, token and retry policy.

One :class:`ChannelConfig` describes a connection; :class:`~teacher_service.client.TeacherClient`
(blocking) and :class:`~teacher_service.client.aio.AsyncTeacherClient` (grpc.aio) both build
their channels from it, so they retry the same way. It is a plain picklable value: a
process that receives one (an ``AsyncVectorEnv`` sub-env) opens its own connection.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import grpc

from teacher_service.api import SERVICE_NAME
from teacher_service.client.retry import Backoff, service_config

__all__ = ["IDEMPOTENT_METHODS", "ChannelConfig"]

_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
_HEALTH_SERVICE = "grpc.health.v1.Health"

IDEMPOTENT_METHODS: tuple[tuple[str, str], ...] = (
    (_HEALTH_SERVICE, "Check"),
    *(
        (SERVICE_NAME, method)
        for method in (
            "GetClassroom",
            "ListClassrooms",
            "GetStudent",
            # Keyed by the client's request_id: a retry gets the task issued to the first try.
            "SampleTask",
            # Keyed by the task id: applied once, acknowledged as a duplicate after that.
            "ReportEpisode",
            "GetCurriculumState",
            "ExportPrior",
            "GetAssessmentPlan",
            # Keyed by its kind: a repeat with the same values is a duplicate.
            "ReportAssessment",
            "GetPool",
        )
    ),
)
"""The unary methods the channel retries on UNAVAILABLE. CreateClassroom, DeleteClassroom,
AddStudent and AddToPool are not: a retry after a lost answer would fail with ALREADY_EXISTS or
NOT_FOUND although the first try worked."""


@dataclass(frozen=True)
class ChannelConfig:
    """A connection to one teacher service (see :class:`TeacherClient` for the fields)."""

    address: str
    token: str | None = None
    tls: bool | bytes | str | Path = False
    timeout: float = 10.0
    retries: int = 5
    backoff_s: float = 0.05
    tls_server_name: str | None = None

    def arguments(self) -> tuple[Any, ...]:
        """The clients' constructor arguments, in their order (``from_config``)."""
        return (
            self.address,
            self.token,
            self.tls,
            self.timeout,
            self.retries,
            self.backoff_s,
            self.tls_server_name,
        )

    @property
    def backoff(self) -> Backoff:
        """The back-off of both the channel's retry policy and the stream's reconnects."""
        return Backoff(initial_s=self.backoff_s, max_s=2.0, attempts=max(1, self.retries))

    @property
    def metadata(self) -> tuple[tuple[str, str], ...]:
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()

    def options(self) -> list[tuple[str, Any]]:
        options: list[tuple[str, Any]] = [
            ("grpc.max_receive_message_length", _MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", _MAX_MESSAGE_BYTES),
            ("grpc.enable_retries", 1),
            ("grpc.service_config", service_config(self.backoff, IDEMPOTENT_METHODS)),
            # gRPC's reconnect back-off grows to 120 s by default: a teacher restarted after
            # a few seconds would then be seen late by every waiting client.
            ("grpc.initial_reconnect_backoff_ms", 100),
            ("grpc.max_reconnect_backoff_ms", 2000),
        ]
        if self.tls_server_name:
            options.append(("grpc.ssl_target_name_override", self.tls_server_name))
        return options

    def credentials(self) -> grpc.ChannelCredentials | None:
        """None for plaintext, else TLS with the configured roots (system ones for True)."""
        if self.tls is False:
            return None
        roots = None
        if isinstance(self.tls, bytes):
            roots = self.tls
        elif isinstance(self.tls, str | Path):
            roots = Path(self.tls).read_bytes()
        return grpc.ssl_channel_credentials(root_certificates=roots)

    def channel(self) -> grpc.Channel:
        """A blocking channel."""
        credentials = self.credentials()
        if credentials is None:
            return grpc.insecure_channel(self.address, options=self.options())
        return grpc.secure_channel(self.address, credentials, options=self.options())

    def aio_channel(self) -> grpc.aio.Channel:
        """A grpc.aio channel, bound to the event loop running when it is first used."""
        credentials = self.credentials()
        if credentials is None:
            return grpc.aio.insecure_channel(self.address, options=self.options())
        return grpc.aio.secure_channel(self.address, credentials, options=self.options())


class ConfiguredClient:
    """What both clients are made of: the configuration of one connection (the arguments
    as :class:`~teacher_service.client.sync.TeacherClient` documents them), made from it
    again in another process (a client pickles as its configuration: a gRPC channel
    cannot cross processes, or event loops). A subclass sets up its connections in
    :meth:`_connections` (made lazily, on first use)."""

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
        self.config = ChannelConfig(
            address, token, tls, timeout, max(1, retries), backoff_s, tls_server_name
        )
        self.address = address
        self.timeout = timeout
        self.retries = self.config.retries
        self.backoff_s = backoff_s
        self._connections()

    def _connections(self) -> None:
        """Set up (empty) the client's connection state."""

    @classmethod
    def from_config(cls, config: ChannelConfig) -> Self:
        return cls(*config.arguments())

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self).from_config, (self.config,))
