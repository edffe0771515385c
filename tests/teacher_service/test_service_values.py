"""Value requests through a real server: a Self-Paced student's client answers with its
value function, on the stream and on unary calls, and a restart replays exactly."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest

from teacher_service import convert
from teacher_service.api import teacher_pb2 as pb
from teacher_service.client import TeacherClient, ValuesNeededError, calls
from teacher_service.client.aio import AsyncTeacherClient
from teacher_service.errors import error_for
from teacher_service.registry.store import Store
from teacher_service.server import create_server
from teacher_service.teachers import make_teacher
from teacher_service.teachers.base import EpisodeData
from teacher_service.testing import running_service
from tests.teacher_service.test_service_restart import Serve

LOW, HIGH, REWARDS = [0.0, 0.0], [3.0, 6.0], (0.0, 1.0)
SP = {"sp_update_frequency": 10, "sp_update_offset": 20, "initial_mean": [0.5, 0.5]}


def observation_of(task: np.ndarray) -> np.ndarray:
    """An initial observation that depends on the task, as an env's would."""
    return np.array([task[0], task[1], task[0] * task[1], 1.0])


def steps_of(task: np.ndarray) -> int:
    return 1 + int(task[0] * 2) % 5


def peak_at(point: list[float]):
    def value_fn(observations: np.ndarray) -> np.ndarray:
        return np.exp(-np.sum((observations[:, :2] - point) ** 2, axis=1))

    return value_fn


class Local:
    """The same teacher in-process, fed what the client sends, valued as it answers."""

    def __init__(self, seed: int, value_fn, **hyperparameters) -> None:
        self.teacher = make_teacher("self-paced", LOW, HIGH, seed, REWARDS, **hyperparameters)
        self.value_fn = value_fn

    def step(self, task: np.ndarray) -> np.ndarray:
        """Apply the episode of ``task`` (the one just issued); the next task."""
        episode = EpisodeData(steps_of(task), observation_of(task))
        wanted = self.teacher.value_request(episode)
        values = None if wanted is None else self.value_fn(wanted)
        self.teacher.update_episode(
            task, 0.0, EpisodeData(episode.steps, episode.initial_observation, values)
        )
        return self.teacher.sample_task()


def run_stream(client: TeacherClient, student: str, value_fn, episodes: int) -> list[list[float]]:
    tasks = []
    with client.episodes("room", student, value_fn=value_fn) as stream:
        task = stream.first()
        for _ in range(episodes):
            tasks.append(task.values.tolist())
            task = stream.report(
                task.task_id,
                0.0,
                steps=steps_of(task.values),
                initial_observation=observation_of(task.values),
            )
        tasks.append(task.values.tolist())
    return tasks


def test_a_stream_s_value_fn_is_asked_and_its_answers_steer_the_curriculum() -> None:
    hyper = {**SP, "zeta": 0.0}  # the values alone move it
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        asked: dict[str, list[np.ndarray]] = {"a": [], "b": []}
        points = {"a": [2.5, 1.0], "b": [0.5, 5.0]}
        for student in ("a", "b"):
            client.add_student("room", student, "self-paced", seed=5, hyperparameters=hyper)
        for student, point in points.items():

            def value_fn(observations, student=student, point=point):
                asked[student].append(observations.copy())
                return peak_at(point)(observations)

            tasks = run_stream(client, student, value_fn, 150)
            local = Local(5, peak_at(point), **hyper)
            expected = [local.teacher.sample_task().tolist()]
            for _ in range(150):
                expected.append(local.step(np.array(expected[-1])).tolist())
            assert tasks == expected  # the same curriculum, the same tasks
            state = client.curriculum("room", student).state
            assert state.gaussians[0].mean == local.teacher.curriculum_state().gaussians[0].mean
            assert state.extra["updates"] == len(asked[student]) > 10
            assert all(rows.shape[1] == 4 for rows in asked[student])
        ends = {s: np.array(client.curriculum("room", s).state.gaussians[0].mean) for s in points}
        for student, point in points.items():
            other = "b" if student == "a" else "a"
            assert np.linalg.norm(ends[student] - point) < np.linalg.norm(ends[other] - point)


def test_unary_reports_ask_the_value_fn_and_refuse_without_one() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        client.add_student("room", "s", "self-paced", seed=2, hyperparameters=SP)
        task = client.sample_task("room", "s")
        applied = 0
        with pytest.raises(ValuesNeededError, match="value_fn"):
            for _ in range(40):
                ack = client.report_episode(
                    "room",
                    "s",
                    task.task_id,
                    0.0,
                    True,
                    steps=5,
                    initial_observation=observation_of(task.values),
                )
                applied += 1
                assert ack.next is not None
                task = ack.next
        assert applied == 3  # 15 steps; the 4th report reaches step 20
        assert client.get_student("room", "s").episodes == 3  # the refused one: not applied
        ack = client.report_episode(
            "room",
            "s",
            task.task_id,
            0.0,
            True,
            steps=5,
            initial_observation=observation_of(task.values),
            value_fn=peak_at([1.0, 1.0]),
        )
        assert not ack.duplicate and ack.episodes == 4 and ack.next is not None
        assert client.curriculum("room", "s").state.extra["updates"] == 1


def test_the_wire_protocol_request_ids_answers_and_duplicates() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        client.add_student("room", "s", "self-paced", seed=2, hyperparameters=SP)
        tasks = []
        task = client.sample_task("room", "s")
        for _ in range(3):  # 15 steps
            tasks.append(task)
            task = client.report_episode(
                "room",
                "s",
                task.task_id,
                0.0,
                True,
                steps=5,
                initial_observation=observation_of(task.values),
            ).next

        def report(answer=None, steps=5, observation=None):
            obs = observation_of(task.values) if observation is None else observation
            result = calls.result(task.task_id, 0.0, None, steps, obs, answer)
            request = pb.ReportEpisodeRequest(
                classroom_id="room", student_id="s", result=result, next_task=True
            )
            try:
                response = client._stub.ReportEpisode(request, timeout=10)
            except grpc.RpcError as error:
                raise error_for(error.code(), error.details()) from None
            return convert.report_ack_from_proto(response)

        asked = report()
        assert asked.value_request is not None and asked.next is None and not asked.duplicate
        np.testing.assert_array_equal(
            asked.value_request.observations, [observation_of(t.values) for t in tasks]
        )
        assert client.get_student("room", "s").episodes == 3  # nothing applied, nothing stored
        request_id = asked.value_request.request_id
        assert report().value_request.request_id == request_id  # the same request again
        stale = report(pb.ValueAnswer(request_id="t1.0/3/deadbeef", values=[0.1, 0.2, 0.3]))
        assert stale.value_request is not None and stale.value_request.request_id == request_id
        with pytest.raises(ValueError, match="2 values; the request asked for 3"):
            report(pb.ValueAnswer(request_id=request_id, values=[0.1, 0.2]))
        with pytest.raises(ValueError, match="finite"):
            report(pb.ValueAnswer(request_id=request_id, values=[0.1, float("nan"), 0.3]))
        with pytest.raises(ValueError, match="steps"):
            report(steps=0)
        with pytest.raises(ValueError, match="initial observation has 3 values"):
            report(observation=np.zeros(3))
        ack = report(pb.ValueAnswer(request_id=request_id, values=[0.1, 0.9, 0.3]))
        assert ack.value_request is None and not ack.duplicate and ack.episodes == 4
        again = report()  # a retry of an applied report: a duplicate, no request
        assert again.duplicate and again.value_request is None
        assert again.next is not None and again.next.task_id == ack.next.task_id
        # A report without episode data is refused for this teacher.
        with pytest.raises(ValueError, match="steps"):
            client.report_episode("room", "s", ack.next.task_id, 0.0)


def test_other_teachers_ignore_episode_data_and_never_ask() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        hyper = {"fit_rate": 20, "max_components": 3}
        client.add_student("room", "plain", "alp-gmm", seed=4, hyperparameters=hyper)
        client.add_student("room", "rich", "alp-gmm", seed=4, hyperparameters=hyper)

        def never(observations):
            raise AssertionError("asked for values")

        seen = {}
        for student in ("plain", "rich"):
            task = client.sample_task("room", student, request_id=f"first-{student}")
            seen[student] = []
            for _ in range(60):
                reward = float(np.exp(-((task.values[0] - 1) ** 2)))
                extra = {}
                if student == "rich":
                    extra = {"steps": 7, "initial_observation": np.ones(5), "value_fn": never}
                task = client.report_episode(
                    "room", student, task.task_id, reward, True, **extra
                ).next
                seen[student].append(task.values.tolist())
        assert seen["plain"] == seen["rich"]


def test_an_observation_too_large_for_one_value_request_is_refused() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        client.add_student("room", "s", "self-paced", seed=2, hyperparameters=SP)
        task = client.sample_task("room", "s")
        with pytest.raises(ValueError, match=r"too large.*at most 2097"):
            client.report_episode(
                "room", "s", task.task_id, 0.0, steps=1, initial_observation=np.zeros(2200)
            )
        ack = client.report_episode(
            "room", "s", task.task_id, 0.0, steps=1, initial_observation=np.zeros(2000)
        )
        assert ack.episodes == 1


def test_the_asyncio_client_answers_with_a_coroutine_value_fn() -> None:
    async def value_fn(observations: np.ndarray) -> np.ndarray:
        await asyncio.sleep(0)
        return peak_at([1.0, 1.0])(observations)

    async def run(address: str) -> list[list[float]]:
        async with AsyncTeacherClient(address) as client:
            tasks = []
            async with client.episodes("room", "s", value_fn=value_fn) as stream:
                task = await stream.first()
                for _ in range(40):
                    tasks.append(task.values.tolist())
                    task = await stream.report(
                        task.task_id,
                        0.0,
                        steps=steps_of(task.values),
                        initial_observation=observation_of(task.values),
                    )
            unary = await client.sample_task("room", "s")
            for _ in range(30):
                ack = await client.report_episode(
                    "room",
                    "s",
                    unary.task_id,
                    0.0,
                    True,
                    steps=3,
                    initial_observation=observation_of(unary.values),
                    value_fn=value_fn,
                )
                unary = ack.next
            return tasks

    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        client.add_student("room", "s", "self-paced", seed=8, hyperparameters=SP)
        tasks = asyncio.run(run(client.address))
        local = Local(8, peak_at([1.0, 1.0]), **SP)
        expected = [local.teacher.sample_task().tolist()]
        for _ in range(39):
            expected.append(local.step(np.array(expected[-1])).tolist())
        assert tasks == expected
        assert client.curriculum("room", "s").state.extra["updates"] > 10


def test_a_restarted_server_replays_the_logged_values_exactly(tmp_path: Path) -> None:
    """Stop and restart on the same file, with snapshots every 7 events (so that replay
    runs reports and updates from the log): the same curriculum, the same next tasks;
    the values are logged with their reports and never asked again."""
    from teacher_service.registry.limits import Limits

    db = str(tmp_path / "service.db")
    limits = Limits(snapshot_every=7)
    server, port = create_server("127.0.0.1:0", db=db, limits=limits)
    server.start()
    client = TeacherClient(f"127.0.0.1:{port}", timeout=10, retries=30, backoff_s=0.05)
    client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
    client.add_student("room", "s", "self-paced", seed=6, hyperparameters=SP)
    asked = []

    def value_fn(observations):
        asked.append(len(observations))
        return peak_at([2.0, 2.0])(observations)

    local = Local(6, peak_at([2.0, 2.0]), **SP)
    with client.episodes("room", "s", value_fn=value_fn) as stream:
        task = stream.first()
        np.testing.assert_array_equal(task.values, local.teacher.sample_task())
        for episode in range(120):
            if episode in (45, 90):  # the server goes away between two reports
                before = client.curriculum("room", "s", recent=0)
                server.stop(grace=0)
                server, _ = create_server(f"127.0.0.1:{port}", db=db, limits=limits)
                server.start()
                after = client.curriculum("room", "s", recent=0)
                assert after.state == before.state and after.version == before.version
            expected = local.step(task.values)
            task = stream.report(
                task.task_id,
                0.0,
                steps=steps_of(task.values),
                initial_observation=observation_of(task.values),
            )
            np.testing.assert_array_equal(task.values, expected)
    assert client.curriculum("room", "s").state == local.teacher.curriculum_state()
    assert len(asked) == local.teacher.iterations > 20  # each update asked once
    client.close()
    server.stop(0.5)
    store = Store(db)
    try:
        (row,) = store.students()
        data = store.report_data_after(row.key, 0)
        assert len(data) == 120
        assert sum(values is not None for _, _, values, _ in data.values()) == len(asked)
    finally:
        store.close()


def test_kill_9_mid_stream_then_restart_continues_exactly(tmp_path: Path) -> None:
    """``classroom serve`` killed while a Self-Paced student streams (a value request in
    flight or about to be): its client reconnects, answers again, and the curriculum is
    the uninterrupted one."""
    server = Serve(tmp_path / "service.db")
    address = server.address
    client = TeacherClient(address, timeout=30, retries=40, backoff_s=0.1)
    client.wait_ready(30)
    client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
    hyper = {**SP, "sp_update_frequency": 3, "sp_update_offset": 3}  # often: kills land on one
    client.add_student("room", "s", "self-paced", seed=11, hyperparameters=hyper)
    total = 400
    progress = [0]
    errors: list[BaseException] = []
    seen: list[list[float]] = []

    def value_fn(observations):
        time.sleep(0.002)  # a critic takes a moment: the kill may land in between
        return peak_at([2.0, 4.0])(observations)

    def train() -> None:
        try:
            own = TeacherClient(address, timeout=30, retries=40, backoff_s=0.1)
            with own.episodes("room", "s", stream_timeout=120, value_fn=value_fn) as stream:
                t = stream.first()
                for _ in range(total):
                    seen.append(t.values.tolist())
                    t = stream.report(
                        t.task_id,
                        0.0,
                        steps=steps_of(t.values),
                        initial_observation=observation_of(t.values),
                    )
                    progress[0] += 1
                seen.append(t.values.tolist())
            own.close()
        except BaseException as error:  # surfaced by the main thread
            errors.append(error)

    thread = threading.Thread(target=train)
    thread.start()
    deadline = time.monotonic() + 60
    while progress[0] < 150 and time.monotonic() < deadline and not errors:
        time.sleep(0.005)
    server.kill9()
    server = Serve(tmp_path / "service.db", address)
    thread.join(180)
    assert not errors, errors
    assert not thread.is_alive()
    local = Local(11, peak_at([2.0, 4.0]), **hyper)
    expected = [local.teacher.sample_task().tolist()]
    for _ in range(total):
        expected.append(local.step(np.array(expected[-1])).tolist())
    assert seen == expected
    assert client.curriculum("room", "s").state == local.teacher.curriculum_state()
    client.close()
    code, _ = server.terminate()
    assert code == 0
