"""The service's threads carry their names at the OS level, where top, py-spy and the load
benchmark's per-thread CPU split see them (Linux only)."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import pytest

from teacher_service.testing import running_service
from teacher_service.threads import name_os_thread

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="OS thread names via prctl")


def os_threads() -> dict[str, str]:
    """This process's threads: their OS name by thread id."""
    names = {}
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            names[task.name] = (task / "comm").read_text().strip()
        except FileNotFoundError:  # the thread ended meanwhile
            pass
    return names


def test_a_thread_takes_its_python_name_truncated_to_the_kernels_15_bytes() -> None:
    seen: list[str] = []

    def run() -> None:
        name_os_thread()
        seen.append(Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text())

    thread = threading.Thread(target=run, name="a-rather-long-thread-name")
    thread.start()
    thread.join()
    assert seen == ["a-rather-long-t\n"]


def test_a_running_service_shows_its_event_loop_store_threads_and_pool(tmp_path: Path) -> None:
    before = os_threads()
    with running_service(str(tmp_path / "service.db")) as (_, client):
        client.create_classroom("room", [0.0], [1.0])
        client.add_student("room", "s", "alp-gmm", seed=0, hyperparameters={"fit_rate": 10})
        task = client.sample_task("room", "s")
        for _ in range(12):  # past the first refit, which runs on the blocking pool
            task = client.report_episode("room", "s", task.task_id, 0.5, next_task=True).next
        started = {name for tid, name in os_threads().items() if tid not in before}
    assert {"teacher-loop", "store-writer", "wal-checkpoint"} <= started
    assert any(name.startswith("teacher-block_") for name in started)
