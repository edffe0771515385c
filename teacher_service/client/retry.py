"""The one back-off policy of the project, for gRPC's retry policy and for hand-retried calls.

Unary calls are retried by gRPC itself: :func:`service_config` turns a :class:`Backoff` into
the channel's service config (``retryPolicy`` on UNAVAILABLE), so a unary call is re-sent
by the channel with the same request message (the same ``request_id`` or ``task_id``, which
is what makes a retry safe: see ``proto/classroom/v1/teacher.proto``). gRPC caps a policy at
5 attempts and cannot retry a stream once it has answered, so two kinds of call still
retry by hand, both through :func:`retry` (or :func:`retry_async`):

* the episode stream, which reopens and re-sends its last report;
* callers that must ride out a longer outage than 5 quick attempts, such as a teacher
  restart (the curriculum wrapper, the student worker): they give a ``deadline_s``.

The caller decides what is transient; :func:`is_transient` is the usual answer
(UNAVAILABLE, or a deadline that ran out while the server was away).
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TypeVar

import grpc

__all__ = ["GRPC_MAX_ATTEMPTS", "Backoff", "is_transient", "retry", "retry_async", "service_config"]

T = TypeVar("T")

GRPC_MAX_ATTEMPTS = 5
"""gRPC treats any ``maxAttempts`` above 5 as 5."""

_TRANSIENT_CODES = frozenset({grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED})


@dataclass(frozen=True)
class Backoff:
    """Exponential back-off: ``initial_s``, times ``multiplier`` per retry, at most ``max_s``.

    A retried call stops after ``attempts`` tries (None: no count limit) or once
    ``deadline_s`` seconds have passed since the first try (None: no time limit),
    whichever comes first; at least one limit must be set.
    """

    initial_s: float = 0.05
    max_s: float = 2.0
    multiplier: float = 2.0
    attempts: int | None = 5
    deadline_s: float | None = None
    jitter: float = 0.0
    """Each sleep is drawn in ``[d * (1 - jitter), d]``: spreads out clients that failed
    together (e.g. every sub-env of a vector env when the teacher restarts)."""

    def __post_init__(self) -> None:
        if self.attempts is None and self.deadline_s is None:
            raise ValueError("Backoff needs attempts or deadline_s (or both)")
        if self.attempts is not None and self.attempts < 1:
            raise ValueError(f"attempts must be at least 1, got {self.attempts}")
        if not (self.initial_s > 0 and self.max_s >= self.initial_s and self.multiplier >= 1):
            raise ValueError(
                f"need 0 < initial_s <= max_s and multiplier >= 1, got {self.initial_s}, "
                f"{self.max_s}, {self.multiplier}"
            )
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError(f"jitter must be in [0, 1], got {self.jitter}")

    def delays(self) -> Iterator[float]:
        """The sleeps between attempts, before jitter (endless; :func:`retry` stops it)."""
        delay = self.initial_s
        while True:
            yield delay
            delay = min(self.max_s, delay * self.multiplier)


def is_transient(error: BaseException) -> bool:
    """True for UNAVAILABLE and DEADLINE_EXCEEDED, as a raw ``grpc.RpcError`` or as the
    client's domain exception (whose ``code`` holds the status)."""
    from teacher_service.errors import UnavailableError

    if isinstance(error, UnavailableError):
        return True
    code = error.code() if isinstance(error, grpc.RpcError) else getattr(error, "code", None)
    return code in _TRANSIENT_CODES


def _schedule(backoff: Backoff) -> Iterator[float]:
    """The sleep before each retry; ends when the attempts or the deadline are spent."""
    start = time.monotonic()
    for attempt, delay in enumerate(backoff.delays(), start=1):
        if backoff.attempts is not None and attempt >= backoff.attempts:
            return
        if backoff.jitter:
            delay *= 1.0 - backoff.jitter * random.random()
        if backoff.deadline_s is not None:
            left = backoff.deadline_s - (time.monotonic() - start)
            if left <= 0:
                return
            delay = min(delay, left)
        yield delay


def retry(
    call: Callable[[], T],
    backoff: Backoff,
    transient: Callable[[BaseException], bool] = is_transient,
    on_retry: Callable[[BaseException, float], None] | None = None,
) -> T:
    """``call()``, called again after a sleep while it raises a transient error.

    The last error is raised as it is once the attempts or the deadline are spent; a
    non-transient error is raised at once. ``on_retry(error, sleep_s)`` runs before
    each sleep (to log, or to drop a broken connection). ``call`` must be safe to
    repeat: it carries the same idempotency key on every attempt.
    """
    schedule = _schedule(backoff)
    while True:
        try:
            return call()
        except Exception as error:
            delay = _delay_before_retry(error, schedule, transient, on_retry)
            if delay is None:
                raise
            time.sleep(delay)


async def retry_async(
    call: Callable[[], Awaitable[T]],
    backoff: Backoff,
    transient: Callable[[BaseException], bool] = is_transient,
    on_retry: Callable[[BaseException, float], None] | None = None,
) -> T:
    """:func:`retry` for coroutines: ``await call()``, sleeping with ``asyncio.sleep``."""
    schedule = _schedule(backoff)
    while True:
        try:
            return await call()
        except Exception as error:
            delay = _delay_before_retry(error, schedule, transient, on_retry)
            if delay is None:
                raise
            await asyncio.sleep(delay)


def _delay_before_retry(
    error: BaseException,
    schedule: Iterator[float],
    transient: Callable[[BaseException], bool],
    on_retry: Callable[[BaseException, float], None] | None,
) -> float | None:
    """The sleep before the next attempt after ``error`` (``on_retry`` told of it), or
    None when ``error`` is to be raised: not transient, or no attempt left."""
    if not transient(error):
        return None
    delay = next(schedule, None)
    if delay is not None and on_retry is not None:
        on_retry(error, delay)
    return delay


def service_config(backoff: Backoff, methods: Iterable[tuple[str, str]]) -> str:
    """The channel's service config (JSON) that retries each ``(service, method)`` of
    ``methods`` on UNAVAILABLE with ``backoff`` (its attempts capped at gRPC's 5).

    Name only unary methods that are safe to repeat: read-only ones, and those keyed by a
    ``request_id`` or ``task_id``. Only UNAVAILABLE is retried: the request never reached a
    server, or the server went away. DEADLINE_EXCEEDED is not, since a call's deadline
    covers all of its attempts.
    """
    attempts = min(GRPC_MAX_ATTEMPTS, backoff.attempts or GRPC_MAX_ATTEMPTS)
    method_config: dict[str, object] = {
        "name": [{"service": service, "method": method} for service, method in methods]
    }
    if attempts > 1:
        method_config["retryPolicy"] = {
            "maxAttempts": attempts,
            "initialBackoff": f"{backoff.initial_s:.3f}s",
            "maxBackoff": f"{backoff.max_s:.3f}s",
            "backoffMultiplier": backoff.multiplier,
            "retryableStatusCodes": ["UNAVAILABLE"],
        }
    return json.dumps({"methodConfig": [method_config]})
