"""Helpers of the dashboard tests: HTTP on loopback, an event-stream reader, toy students."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from typing import Any

from student_worker.toy import ToyStudent

LOW, HIGH = [0.0, 0.0], [3.0, 6.0]
NAMES = ["stump height", "stump spacing"]
REWARDS = (0.0, 1.0)


def get(
    url: str, headers: dict[str, str] | None = None, method: str = "GET", data: bytes | None = None
) -> tuple[int, dict[str, str], str]:
    """(status, headers, body) of one request; no redirect is followed."""

    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args: Any, **kwargs: Any) -> None:
            return None

    opener = urllib.request.build_opener(NoRedirect)
    request = urllib.request.Request(url, data=data, headers=headers or {}, method=method)
    try:
        with opener.open(request, timeout=10) as response:
            return response.status, dict(response.headers), response.read().decode()
    except urllib.error.HTTPError as error:
        return error.code, dict(error.headers), error.read().decode()


class EventStream:
    """Reads a Server-Sent Events stream on a thread: ``events`` as (name, data)."""

    def __init__(self, url: str, headers: dict[str, str] | None = None) -> None:
        request = urllib.request.Request(url, headers=headers or {})
        self.response = urllib.request.urlopen(request, timeout=30)
        self.events: list[tuple[str, Any]] = []
        self.ended = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        name, data = "message", []
        try:
            for raw in self.response:
                line = raw.decode().rstrip("\n")
                if line.startswith("event: "):
                    name = line[7:]
                elif line.startswith("data: "):
                    data.append(line[6:])
                elif not line:
                    if data:
                        self.events.append((name, json.loads("".join(data))))
                    name, data = "message", []
        except (OSError, ValueError, AttributeError):  # AttributeError: closed meanwhile
            pass
        finally:
            self.ended.set()

    def updates(self) -> list[dict[str, Any]]:
        return [data["parts"] for name, data in self.events if name == "update"]

    def wait_for(self, predicate: Callable[[], Any], timeout: float = 15.0) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            time.sleep(0.05)
        raise AssertionError(f"not within {timeout} s; events: {[n for n, _ in self.events]}")

    def close(self) -> None:
        # Shut the socket first: the reader thread holds the buffer's lock while it waits.
        with contextlib.suppress(OSError, AttributeError):
            self.response.fp.raw._sock.shutdown(socket.SHUT_RDWR)
        self.ended.wait(5)
        self.response.close()


def figure(part: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(part["figure"]))


def drive(client: Any, room: str, student_id: str, learner: ToyStudent, episodes: int) -> None:
    with client.episodes(room, student_id) as stream:
        task = stream.first()
        for _ in range(episodes):
            task = stream.report(task.task_id, learner.episode(task.values))


def toy(seed: int = 3) -> ToyStudent:
    return ToyStudent(LOW, HIGH, seed=seed)


def wait_until(predicate: Callable[[], Any], timeout: float = 15.0, what: str = "") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout} s: {what}")
