"""TeacherClient as a training loop uses it: errors, retries, and a stream across restarts."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from teacher_service.client import TeacherClient
from teacher_service.errors import NotFoundError, UnavailableError
from teacher_service.server import create_server
from teacher_service.teachers import make_teacher
from teacher_service.testing import running_service

FAST = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}


def reward_of(task: np.ndarray) -> float:
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


def test_errors_come_back_as_domain_exceptions() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", [0, 0], [1, 1])
        client.add_student("room", "s", "random", seed=1)
        with pytest.raises(NotFoundError, match="no classroom 'nope'"):
            client.get_classroom("nope")
        task = client.sample_task("room", "s")
        with pytest.raises(ValueError, match="finite"):
            client.report_episode("room", "s", task.task_id, float("nan"))
        # A failed report leaves the stream usable: it reconnects on the next report.
        with client.episodes("room", "s") as stream:
            first = stream.first()
            with pytest.raises(ValueError, match="finite"):
                stream.report(first.task_id, float("inf"))
            nxt = stream.report(first.task_id, 0.5)
            assert nxt.task_id != first.task_id


def test_unavailable_after_bounded_retries() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once the socket closes
    with TeacherClient(f"127.0.0.1:{port}", timeout=1, retries=3, backoff_s=0.01) as client:
        t0 = time.monotonic()
        with pytest.raises(UnavailableError):
            client.list_classrooms()
        assert time.monotonic() - t0 < 10


def test_stream_survives_a_server_restart_on_the_same_port(tmp_path: Path) -> None:
    db = str(tmp_path / "service.db")
    server, port = create_server("127.0.0.1:0", db=db)
    server.start()
    client = TeacherClient(f"127.0.0.1:{port}", timeout=5, retries=30, backoff_s=0.05)
    client.create_classroom("room", [0, 0], [3, 6], reward_range=(0, 1))
    client.add_student("room", "s", "alp-gmm", seed=4, hyperparameters=FAST)
    local = make_teacher("alp-gmm", [0, 0], [3, 6], seed=4, reward_range=(0, 1), **FAST)
    with client.episodes("room", "s") as stream:
        task = stream.first()
        for episode in range(60):
            np.testing.assert_array_equal(task.values, local.sample_task())
            local.update(task.values, reward_of(task.values))
            if episode == 30:  # the server goes away between two reports, then comes back
                server.stop(grace=0)
                server, _ = create_server(f"127.0.0.1:{port}", db=db)
                server.start()
            task = stream.report(task.task_id, reward_of(task.values))
    assert client.get_student("room", "s").episodes == 60
    assert client.curriculum("room", "s").state == local.curriculum_state()
    client.close()
    server.stop(0.5)


def test_watch_ends_at_its_deadline() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", [0], [1])
        client.add_student("room", "s", "random", seed=1)
        t0 = time.monotonic()
        views = list(client.watch_curriculum("room", "s", timeout=1.0))
        assert len(views) == 1 and views[0].state.algorithm == "random"
        assert time.monotonic() - t0 < 5
