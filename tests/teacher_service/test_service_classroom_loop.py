"""A large pool does not stall the service (issue 26): while an AddStudent freezes a pool
of thousands of elders, or a final assessment of 250,000 returns joins the pool, the
event loop keeps answering other calls (health here), because the heavy part of each
runs off the loop, in the registry's blocking executor (docs/server-concurrency.md).

The checks count the calls answered in the middle half of the big call, with a
generous bound; they assert no speed. Before the fix the loop was held for all of the
call but its first moments (the transfer) and its last (the commit): seconds went by
without an answer, and none came in the middle half."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teacher_service.client import TeacherClient
from teacher_service.models import AssessmentPlan
from teacher_service.server import create_server
from teacher_service.testing import running_service, store_pool, synthetic_elder

LOW, HIGH, REWARDS = [0.0, 0.0], [1.0, 1.0], (0.0, 1.0)
GRID, PRETRAIN = 4, 30
ELDERS = 3000
ANSWERED_AT_LEAST = 1
"""Health calls begun and answered in the middle half of the big call: with the loop
free, several (one takes a few ms); with the loop held, none."""


@contextmanager
def serving(db: str) -> Iterator[tuple[TeacherClient, str]]:
    """A real server on a free port over ``db``: a client and the address."""
    server, port = create_server("127.0.0.1:0", db=db)
    server.start()
    address = f"127.0.0.1:{port}"
    client = TeacherClient(address, timeout=300)
    try:
        yield client, address
    finally:
        client.close()
        server.stop(grace=1.0)


@pytest.fixture
def service_with_a_big_pool(tmp_path: Path) -> Iterator[tuple[TeacherClient, str]]:
    """A served file whose classroom "room" holds 3,000 (synthetic) elders."""
    db = str(tmp_path / "pool.db")
    with running_service(db=db) as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
    rng = np.random.default_rng(0)
    elders = [
        (f"r{i % 4}", synthetic_elder(rng, f"e{i}", LOW, HIGH, REWARDS, GRID, PRETRAIN))
        for i in range(ELDERS)
    ]
    store_pool(db, "room", elders)
    with serving(db) as served:
        yield served


def answered_during(address: str, big_call: Callable[[], Any]) -> int:
    """How many health calls were begun and answered in the middle half of ``big_call``
    (a second connection asks them, one after the other, all along)."""
    prober = TeacherClient(address, timeout=300)
    prober.health()  # connected before the big call starts
    window: list[float] = []
    answered: list[tuple[float, float]] = []
    done = threading.Event()

    def probe() -> None:
        while not done.is_set():
            begun = time.perf_counter()
            prober.health()
            answered.append((begun, time.perf_counter()))

    thread = threading.Thread(target=probe)
    thread.start()
    try:
        window.append(time.perf_counter())
        big_call()
        window.append(time.perf_counter())
    finally:
        done.set()
        thread.join()
        prober.close()
    start, end = window
    quarter = (end - start) / 4
    return sum(1 for b, e in answered if b > start + quarter and e < end - quarter)


# Slow tier: timing-sensitive on a loaded 2-core machine (it failed a fresh-clone run
# even with three tries); the FINAL-assessment test below stays in the fast tier.
@pytest.mark.slow
def test_adding_a_student_over_a_big_pool_leaves_the_loop_free(
    service_with_a_big_pool: tuple[TeacherClient, str],
) -> None:
    client, address = service_with_a_big_pool
    hyper = {"pretest_grid": GRID, "pretrain_episodes": PRETRAIN, "k": 5}
    # Up to three students: on a loaded machine one AddStudent (~0.1-0.2 s) can end before
    # a health call gets a core; with the loop held, every try answers none.
    counts = []
    for name in ("new", "new-2", "new-3"):
        counts.append(
            answered_during(
                address,
                lambda name=name: client.add_student("room", name, "classroom-again", 1, hyper),
            )
        )
        if counts[-1] >= ANSWERED_AT_LEAST:
            break
    assert counts[-1] >= ANSWERED_AT_LEAST, f"{counts} health calls answered amid AddStudent"
    choice = client.curriculum("room", "new").classroom_choice
    assert choice is not None and len(choice.elders) == ELDERS


def test_a_big_final_assessment_leaves_the_loop_free(tmp_path: Path) -> None:
    grid = 500  # 250,000 returns per assessment
    fast = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}
    with serving(str(tmp_path / "final.db")) as (client, address):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        plan = AssessmentPlan(grid, 20, join_pool=True, kind="r0")
        client.add_student("room", "elder", "alp-gmm", 1, fast, assessments=plan)
        with client.episodes("room", "elder") as stream:
            task = stream.first()
            for _ in range(40):
                reward = float(np.exp(-np.sum((task.values - 0.3) ** 2)))
                task = stream.report(task.task_id, reward)
        rng = np.random.default_rng(1)
        pretest = rng.uniform(0.0, 0.5, grid * grid)
        client.report_assessment("room", "elder", "pretest", 20, pretest)
        acks = []
        count = answered_during(
            address,
            lambda: acks.append(
                client.report_assessment("room", "elder", "final", 40, pretest + 0.1)
            ),
        )
        assert acks[0].joined_pool, acks[0].pool_refusal
        assert count >= ANSWERED_AT_LEAST, f"{count} health calls answered amid the assessment"
        (member,) = client.pool("room")
        assert member.student_id == "elder" and len(member.elder["final"]) == grid * grid
