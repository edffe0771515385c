"""Domain errors of the teacher service and the one place they become gRPC status codes.

The registry raises these (and the teachers raise ``ValueError``); the servicer never picks
a status code itself: it calls :func:`status_for` on whatever escaped the domain.
"""

from __future__ import annotations

from collections.abc import Iterable

import grpc

__all__ = [
    "AlreadyExistsError",
    "DataLossError",
    "DeadlineExceededError",
    "FailedPreconditionError",
    "NotFoundError",
    "ResourceExhaustedError",
    "ServiceError",
    "StoreError",
    "UnauthenticatedError",
    "UnavailableError",
    "error_for",
    "shown",
    "shown_all",
    "status_for",
]

SHOWN_CHARS = 60
"""How much of an input value an error message repeats (see :func:`shown`)."""

MAX_DETAILS_BYTES = 4096
"""The most a status message may take on the wire (grpc percent-encodes every byte
outside printable ASCII in three): a longer one is cut. grpc refuses trailers over 16 KiB
with RESOURCE_EXHAUSTED ('metadata size exceeds hard limit'), which would hide the real
status code."""


def shown(value: object) -> str:
    """``repr(value)``, cut to a readable length: error messages never repeat a huge input.

    Every message that echoes what a client sent (an id, a name, a kind, a vector) shows
    it through this, so that its length is bounded whatever the input was."""
    text = repr(value)
    if len(text) <= SHOWN_CHARS:
        return text
    size = f" ({len(value)} characters)" if isinstance(value, str) else ""
    if isinstance(value, list | tuple):
        size = f" ({len(value)} items)"
    return f"{text[: SHOWN_CHARS - 3]}...{size}"


def shown_all(values: Iterable[object], most: int = 5) -> str:
    """The first ``most`` of ``values``, each :func:`shown`, and how many more there are."""
    items = list(values)
    text = ", ".join(shown(v) for v in items[:most])
    return text + (f" and {len(items) - most} more" if len(items) > most else "")


def _cut(details: str) -> str:
    """``details`` cut to :data:`MAX_DETAILS_BYTES` as grpc will encode it."""
    budget = MAX_DETAILS_BYTES - 64
    if len(details) * 12 <= budget:  # 4 UTF-8 bytes a character at most, 3 each encoded
        return details
    cost = 0
    for i, char in enumerate(details[:budget]):
        cost += sum(1 if 0x20 <= b <= 0x7E and b != 0x25 else 3 for b in char.encode())
        if cost > budget:
            return f"{details[:i]}... (message cut: {len(details):,} characters)"
    if len(details) > budget:
        return f"{details[:budget]}... (message cut: {len(details):,} characters)"
    return details


class ServiceError(Exception):
    """Base class of the service's domain errors; ``str(error)`` is for a person."""

    code: grpc.StatusCode | None = None
    """On the client side, the status code the server answered with."""


class NotFoundError(ServiceError):
    """An unknown classroom, student or task id."""


class AlreadyExistsError(ServiceError):
    """A classroom or student id that is already taken."""


class FailedPreconditionError(ServiceError):
    """A valid request the current state cannot serve (e.g. a prior not fitted yet)."""


class ResourceExhaustedError(ServiceError):
    """A per-student or per-server limit was reached."""


class DeadlineExceededError(ServiceError):
    """The server's own time limit ran out (e.g. a stream that never sent its ``open``)."""


class UnavailableError(ServiceError):
    """The service is shutting down or lost its store; retry elsewhere or later."""


class UnauthenticatedError(ServiceError):
    """The call lacked the service's bearer token (client side only)."""


class StoreError(ServiceError):
    """The durable store failed: what was not committed was not acknowledged."""


class DataLossError(StoreError):
    """One student's stored state cannot be read back (a log that does not replay, a
    snapshot that does not decode, an unreadable spec): that student cannot be served,
    the others are. Its rows are left as they are, for a person to repair."""


_CODES: tuple[tuple[type[BaseException], grpc.StatusCode], ...] = (
    (NotFoundError, grpc.StatusCode.NOT_FOUND),
    (AlreadyExistsError, grpc.StatusCode.ALREADY_EXISTS),
    (FailedPreconditionError, grpc.StatusCode.FAILED_PRECONDITION),
    (ResourceExhaustedError, grpc.StatusCode.RESOURCE_EXHAUSTED),
    (UnavailableError, grpc.StatusCode.UNAVAILABLE),
    (DataLossError, grpc.StatusCode.DATA_LOSS),  # before StoreError, its base class
    (DeadlineExceededError, grpc.StatusCode.DEADLINE_EXCEEDED),
    (StoreError, grpc.StatusCode.UNAVAILABLE),
    # The teachers and the proto converters report bad input as ValueError.
    (ValueError, grpc.StatusCode.INVALID_ARGUMENT),
)


def status_for(error: BaseException) -> tuple[grpc.StatusCode, str]:
    """The status code and message a client sees for ``error`` (the message cut to
    :data:`MAX_DETAILS_BYTES`, should one still repeat a long input)."""
    for kind, code in _CODES:
        if isinstance(error, kind):
            return code, _cut(str(error) or kind.__name__)
    return grpc.StatusCode.INTERNAL, _cut(f"internal error ({type(error).__name__}): {error}")


def error_for(code: grpc.StatusCode, details: str) -> Exception:
    """The client-side exception for a status: the inverse of :func:`status_for`.

    INVALID_ARGUMENT becomes ``ValueError``, as it was raised on the server; codes with no
    domain meaning become a :class:`ServiceError` whose ``code`` attribute holds them.
    """
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return ValueError(details)
    kinds: dict[grpc.StatusCode, type[ServiceError]] = {
        grpc.StatusCode.NOT_FOUND: NotFoundError,
        grpc.StatusCode.ALREADY_EXISTS: AlreadyExistsError,
        grpc.StatusCode.FAILED_PRECONDITION: FailedPreconditionError,
        grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
        grpc.StatusCode.UNAVAILABLE: UnavailableError,
        grpc.StatusCode.DATA_LOSS: DataLossError,
        grpc.StatusCode.UNAUTHENTICATED: UnauthenticatedError,
    }
    error = kinds.get(code, ServiceError)(f"{code.name}: {details}")
    error.code = code
    return error
