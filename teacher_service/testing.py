"""Helpers to run a real teacher service for tests, benchmarks and notebooks."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from teacher_service.client import TeacherClient
from teacher_service.server import TeacherServer, create_server

__all__ = ["running_service"]


@contextmanager
def running_service(
    db: str = ":memory:", client_kwargs: dict[str, Any] | None = None, **server_kwargs: Any
) -> Iterator[tuple[TeacherServer, TeacherClient]]:
    """A started server on a free loopback port and a client connected to it."""
    server, port = create_server("127.0.0.1:0", db=db, **server_kwargs)
    server.start()
    client = TeacherClient(f"127.0.0.1:{port}", **(client_kwargs or {}))
    try:
        yield server, client
    finally:
        client.close()
        server.stop(grace=1.0)
