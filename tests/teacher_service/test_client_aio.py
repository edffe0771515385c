"""AsyncTeacherClient: the blocking client's methods as coroutines, on a real server."""

from __future__ import annotations

import asyncio
import inspect
from pathlib import Path

import numpy as np
import pytest

from teacher_service.client import AsyncTeacherClient, TeacherClient
from teacher_service.errors import NotFoundError
from teacher_service.server import create_server
from teacher_service.teachers import make_teacher
from teacher_service.testing import running_service

FAST = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}


def reward_of(task: np.ndarray) -> float:
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


def public(cls: type) -> dict[str, inspect.Signature]:
    return {
        name: inspect.signature(member)
        for name, member in vars(cls).items()
        if callable(member) and not name.startswith("_") and name != "from_config"
    }


def test_the_same_methods_with_the_same_arguments() -> None:
    blocking, aio = public(TeacherClient), public(AsyncTeacherClient)
    assert blocking.keys() == aio.keys()
    for name, signature in blocking.items():
        assert list(signature.parameters) == list(aio[name].parameters), name
    for name in aio:
        if name not in ("episodes", "watch_curriculum"):
            assert inspect.iscoroutinefunction(getattr(AsyncTeacherClient, name)), name
    assert inspect.isasyncgenfunction(AsyncTeacherClient.watch_curriculum)


def test_an_asyncio_trainer_gets_the_same_curriculum(tmp_path: Path) -> None:
    local = make_teacher("alp-gmm", [0, 0], [3, 6], seed=4, reward_range=(0, 1), **FAST)

    async def train(address: str) -> None:
        async with AsyncTeacherClient(address) as client:
            await client.wait_ready()
            assert await client.health() == "SERVING"
            await client.create_classroom("room", [0, 0], [3, 6], reward_range=(0, 1))
            await client.add_student("room", "s", "alp-gmm", seed=4, hyperparameters=FAST)
            with pytest.raises(NotFoundError, match="no classroom 'nope'"):
                await client.get_classroom("nope")
            watch = client.watch_curriculum("room", "s", timeout=60)
            assert (await anext(watch)).version == 0
            async with client.episodes("room", "s") as stream:
                task = await stream.first()
                for _ in range(45):
                    np.testing.assert_array_equal(task.values, local.sample_task())
                    local.update(task.values, reward_of(task.values))
                    task = await stream.report(task.task_id, reward_of(task.values))
                with pytest.raises(ValueError, match="finite"):
                    await stream.report(task.task_id, float("nan"))
            # Two refits (20 and 40 episodes), pushed to the watcher.
            assert (await anext(watch)).version == 1
            assert (await anext(watch)).version == 2
            await watch.aclose()
            # Unary, with a retried SampleTask: the same request id, the same task.
            ack = await client.report_episode(
                "room", "s", task.task_id, reward_of(task.values), next_task=True
            )
            assert not ack.duplicate and ack.episodes == 46 and ack.next is not None
            again = await client.report_episode("room", "s", task.task_id, 0.0, next_task=True)
            assert again.duplicate and again.next is not None
            assert again.next.task_id == ack.next.task_id
            first = await client.sample_task("room", "s", request_id="req-1")
            retried = await client.sample_task("room", "s", request_id="req-1")
            assert retried.task_id == first.task_id
            view = await client.curriculum("room", "s", recent=5)
            assert view.state.episodes == 46 and len(view.recent_rewards) == 5
            student = await client.get_student("room", "s")
            assert student.outstanding_tasks == 2  # ack.next and first
            assert [c.classroom_id for c in await client.list_classrooms()] == ["room"]

    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        asyncio.run(train(client.address))
        assert client.get_student("room", "s").episodes == 46


def test_an_async_stream_survives_a_server_restart_on_the_same_port(tmp_path: Path) -> None:
    db = str(tmp_path / "service.db")
    server, port = create_server("127.0.0.1:0", db=db)
    server.start()
    with TeacherClient(f"127.0.0.1:{port}") as setup:
        setup.create_classroom("room", [0, 0], [3, 6], reward_range=(0, 1))
        setup.add_student("room", "s", "alp-gmm", seed=4, hyperparameters=FAST)
    local = make_teacher("alp-gmm", [0, 0], [3, 6], seed=4, reward_range=(0, 1), **FAST)

    async def train() -> None:
        nonlocal server
        client = AsyncTeacherClient(f"127.0.0.1:{port}", retries=30)
        async with client.episodes("room", "s") as stream:
            task = await stream.first()
            for episode in range(50):
                np.testing.assert_array_equal(task.values, local.sample_task())
                local.update(task.values, reward_of(task.values))
                if episode == 25:  # the server goes away between two reports, then comes back
                    server.stop(grace=0)
                    server, _ = create_server(f"127.0.0.1:{port}", db=db)
                    server.start()
                task = await stream.report(task.task_id, reward_of(task.values))
        assert (await client.get_student("room", "s")).episodes == 50
        await client.close()

    asyncio.run(train())
    server.stop(0.5)


def test_classroom_teaching_calls_as_coroutines() -> None:
    from teacher_service.models import AssessmentPlan
    from tests.teacher_service.classroom_helpers import CELLS, HIGH, LOW, REWARDS, drive, toy

    with running_service() as (_, blocking):
        blocking.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        learner = toy(0)

        async def elder() -> None:
            async with AsyncTeacherClient(blocking.address) as client:
                plan = AssessmentPlan(CELLS, 50, join_pool=False, kind="r0")
                info = await client.add_student(
                    "room", "e", "alp-gmm", seed=1, hyperparameters=FAST, assessments=plan
                )
                assert info.assessments is not None and info.assessments.kind == "r0"
                tasks = (await client.assessment_plan("room", "e")).tasks
                assert tasks.shape == (CELLS**2, 2)
                await asyncio.to_thread(drive, blocking, "room", "e", learner, 50)
                pre = await client.report_assessment(
                    "room", "e", "pretest", 50, learner.profile(tasks)
                )
                assert not pre.duplicate and pre.choice is None
                await asyncio.to_thread(drive, blocking, "room", "e", learner, 100)
                await client.report_assessment("room", "e", "final", 150, learner.profile(tasks))
                member = await client.add_to_pool("room", "e")
                assert [m.student_id for m in await client.pool("room")] == [member.student_id]

        asyncio.run(elder())
