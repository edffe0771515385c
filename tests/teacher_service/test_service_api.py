"""The service over a real loopback channel: every RPC, as a user of TeacherClient sees it."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from teacher_service.api import teacher_pb2 as pb
from teacher_service.client import TeacherClient
from teacher_service.server import TeacherServer
from teacher_service.teachers import make_teacher
from teacher_service.testing import running_service

FAST = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}


def reward_of(task: np.ndarray) -> float:
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


@pytest.fixture()
def service() -> Iterator[tuple[TeacherServer, TeacherClient]]:
    with running_service() as pair:
        pair[1].create_classroom(
            "room", low=[0, 0], high=[3, 6], names=["height", "spacing"], reward_range=(0, 1)
        )
        yield pair


def test_classroom_lifecycle(service: tuple[TeacherServer, TeacherClient]) -> None:
    _, client = service
    room = client.get_classroom("room")
    assert room.spec.names == ("height", "spacing") and room.spec.reward_range == (0.0, 1.0)
    client.create_classroom("other", low=[-1], high=[1])
    assert [c.classroom_id for c in client.list_classrooms()] == ["other", "room"]
    assert client.get_classroom("other").spec.names == ("x0",)
    client.delete_classroom("other")
    assert [c.classroom_id for c in client.list_classrooms()] == ["room"]


def test_stream_matches_the_in_process_teacher(
    service: tuple[TeacherServer, TeacherClient],
) -> None:
    """Over the wire, a student gets exactly the tasks the library teacher proposes."""
    _, client = service
    info = client.add_student("room", "s0", "alp-gmm", seed=7, hyperparameters=FAST)
    assert info.teacher.hyperparameters["fit_rate"] == 20
    local = make_teacher("alp-gmm", [0, 0], [3, 6], seed=7, reward_range=(0, 1), **FAST)
    changes = 0
    with client.episodes("room", "s0") as stream:
        task = stream.first()
        for _ in range(70):
            expected = local.sample_task()
            np.testing.assert_array_equal(task.values, expected)
            local.update(expected, reward_of(expected))
            task = stream.report(task.task_id, reward_of(task.values), task=task.values)
            assert stream.last is not None
            changes += stream.last.curriculum_changed
    assert changes == 3  # fits at 20, 40, 60 episodes
    view = client.curriculum("room", "s0", recent=10)
    assert view.state == local.curriculum_state()
    assert view.recent_tasks.shape == (10, 2) and view.version == 3
    student = client.get_student("room", "s0")
    assert (student.episodes, student.tasks_issued, student.outstanding_tasks) == (70, 71, 1)


def test_unary_reports_are_idempotent(service: tuple[TeacherServer, TeacherClient]) -> None:
    _, client = service
    client.add_student("room", "r", "random", seed=1)
    task = client.sample_task("room", "r")
    first = client.report_episode("room", "r", task.task_id, 0.5, next_task=True)
    retry = client.report_episode("room", "r", task.task_id, 0.5, next_task=True)
    assert not first.duplicate and retry.duplicate and retry.episodes == 1
    assert first.next is not None and retry.next is not None
    assert retry.next.task_id == first.next.task_id


def test_a_repeated_sample_task_request_gets_the_same_task(
    service: tuple[TeacherServer, TeacherClient],
) -> None:
    """What TeacherClient's retries rely on: the same request_id, the same task."""
    _, client = service
    client.add_student("room", "r", "alp-gmm", seed=3)
    request = pb.SampleTaskRequest(classroom_id="room", student_id="r", request_id="a1b2")
    first = client._stub.SampleTask(request, timeout=10)
    again = client._stub.SampleTask(request, timeout=10)
    assert again.task_id == first.task_id and list(again.values) == list(first.values)
    fresh = client.sample_task("room", "r")  # a new request id
    assert fresh.task_id != first.task_id
    assert client.get_student("room", "r").outstanding_tasks == 2


def test_priors_from_a_student_and_uploaded(service: tuple[TeacherServer, TeacherClient]) -> None:
    _, client = service
    client.add_student("room", "first", "alp-gmm", seed=3, hyperparameters=FAST)
    with client.episodes("room", "first") as stream:
        task = stream.first()
        for _ in range(60):
            task = stream.report(task.task_id, reward_of(task.values))
    prior = client.export_prior("room", "first")
    assert len(prior.gmms) == 3
    local = make_teacher("alp-gmm", [0, 0], [3, 6], seed=3, reward_range=(0, 1), **FAST)
    for _ in range(60):
        t = local.sample_task()
        local.update(t, reward_of(t))
    assert prior.to_dict() == local.export_prior().to_dict()  # the message round-trips exactly
    with pytest.raises(TypeError, match="prior must be a Prior"):  # its JSON form is not one
        client.add_student("room", "bad", "again-r", seed=4, prior=prior.to_dict())  # type: ignore[arg-type]
    a = client.add_student("room", "in", "in-p", seed=4, prior_from="first")
    b = client.add_student("room", "again", "again-r", seed=4, prior=prior)
    assert (a.prior_origin, b.prior_origin) == ("student:first", "uploaded")
    view = client.curriculum("room", "in")
    assert view.state.in_index == 0 and view.state.gaussians
    assert all(g.source == "in" for g in view.state.gaussians)


def test_watch_streams_every_refit(service: tuple[TeacherServer, TeacherClient]) -> None:
    _, client = service
    client.add_student("room", "w", "alp-gmm", seed=2, hyperparameters=FAST)
    seen: list[int] = []
    ready = threading.Event()

    def watch() -> None:
        for view in client.watch_curriculum("room", "w", timeout=20):
            seen.append(view.state.fit_count)
            ready.set()
            if view.state.fit_count == 2:
                return

    watcher = threading.Thread(target=watch)
    watcher.start()
    assert ready.wait(10)
    with client.episodes("room", "w") as stream:
        task = stream.first()
        for _ in range(40):
            task = stream.report(task.task_id, reward_of(task.values))
    watcher.join(20)
    assert not watcher.is_alive()
    assert seen == [0, 1, 2]


def test_curriculum_state_shows_the_end_of_again_r_expert_curriculum(
    service: tuple[TeacherServer, TeacherClient],
) -> None:
    """GetCurriculumState shows AGAIN-R's stop (extra ``in_stopped``, the live Gaussians
    alone, 10% random) and the report that caused it says the curriculum changed."""
    from tests.teacher_service.conftest import handmade_prior

    _, client = service
    prior = handmade_prior([0.5])  # one GMM: IN-R is on its last from the start
    hyper = {**FAST, "stop_after": 5}
    client.add_student("room", "a", "again-r", seed=4, hyperparameters=hyper, prior=prior)
    assert client.get_student("room", "a").teacher.hyperparameters["stop_at_end"] is True
    local = make_teacher("again-r", [0, 0], [3, 6], 4, (0, 1), prior=prior, **hyper)
    changed = []
    with client.episodes("room", "a") as stream:
        task = stream.first()
        for _ in range(30):
            expected = local.sample_task()
            np.testing.assert_array_equal(task.values, expected)
            local.update(expected, reward_of(expected))
            task = stream.report(task.task_id, reward_of(task.values))
            assert stream.last is not None
            changed.append(stream.last.curriculum_changed)
    assert [i + 1 for i, c in enumerate(changed) if c] == [20, 25]  # the fit, the stop
    view = client.curriculum("room", "a")
    assert view.state.extra["in_stopped"] == 1.0 and view.state.extra["episodes_at_end"] == 5
    assert view.state.random_ratio == 0.1
    assert {g.source for g in view.state.gaussians} == {"alp-gmm"}
    assert view.state == local.curriculum_state()


def test_health_and_reflection(service: tuple[TeacherServer, TeacherClient]) -> None:
    server, client = service
    assert client.health() == "SERVING"
    channel = client._channel
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    responses = stub.ServerReflectionInfo(
        iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5
    )
    names = {s.name for s in next(responses).list_services_response.service}
    assert {"classroom.v1.TeacherService", "grpc.health.v1.Health"} <= names
    health = health_pb2_grpc.HealthStub(channel)
    request = health_pb2.HealthCheckRequest(service="classroom.v1.TeacherService")
    assert health.Check(request, timeout=5).status == health_pb2.HealthCheckResponse.SERVING
    server.stop(grace=0.5)
    with pytest.raises(grpc.RpcError):
        health.Check(request, timeout=1)
