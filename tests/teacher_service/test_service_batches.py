"""Several results per RunEpisodes message (EpisodeResults), through a real server and the
raw generated stub, as a client written from the .proto alone would send them.

A batch must be applied exactly as the same results sent one message each: same tasks,
same curriculum, same durable log; a retried batch is acknowledged, not applied again; a
refused result leaves the ones before it applied and durable; a result that needs value
estimates ends the batch's answers with its value request.
"""

from __future__ import annotations

import queue
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest

from teacher_service.api import MAX_RESULTS_PER_MESSAGE
from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.testing import running_service
from tests.teacher_service.conftest import same_state

ROOM = "room"
FAST_ALP_GMM = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}
SP = {"sp_update_frequency": 10, "sp_update_offset": 20, "initial_mean": [0.5, 0.5]}
COPIES = 4
"""Tasks a worker holds at once (a vector environment's copies)."""


def reward_of(values: Any) -> float:
    task = np.asarray(values)
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


def observation_of(values: Any) -> list[float]:
    task = np.asarray(values)
    return [task[0], task[1], task[0] * task[1], 1.0]


def value_of(observations: np.ndarray) -> np.ndarray:
    return np.exp(-np.sum((observations[:, :2] - [1.0, 1.0]) ** 2, axis=1))


class RawStream:
    """A RunEpisodes call on the generated stub, one request and one response at a time."""

    def __init__(self, stub: Any, student: str) -> None:
        self._requests: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._responses = stub.RunEpisodes(iter(self._requests.get, None), timeout=60)
        opening = pb.RunEpisodesRequest.Open(classroom_id=ROOM, student_id=student, first_task=True)
        self.first = self.send(pb.RunEpisodesRequest(open=opening))

    def send(self, request: pb.RunEpisodesRequest) -> pb.RunEpisodesResponse:
        self._requests.put(request)
        return next(self._responses)

    def close(self) -> None:
        self._requests.put(None)
        self._responses.cancel()


def result_of(task: pb.Task, sp: bool = False) -> pb.EpisodeResult:
    result = pb.EpisodeResult(task_id=task.task_id, reward=reward_of(task.values))
    if sp:
        result.reward = 0.0
        result.steps = 1 + int(task.values[0] * 2) % 5
        result.initial_observation.extend(observation_of(task.values))
    return result


def with_values(result: pb.EpisodeResult, wanted: pb.ValueRequest) -> pb.EpisodeResult:
    rows = np.array(wanted.observations).reshape(wanted.count, wanted.observation_size)
    valued = pb.EpisodeResult()
    valued.CopyFrom(result)
    valued.values.request_id = wanted.request_id
    valued.values.values.extend(value_of(rows).tolist())
    return valued


def send_one_by_one(stream: RawStream, results: list[pb.EpisodeResult]) -> list[pb.Task]:
    """Each result its own message (answering value requests): the next tasks."""
    tasks = []
    for result in results:
        response = stream.send(pb.RunEpisodesRequest(result=result))
        if response.HasField("value_request"):
            valued = with_values(result, response.value_request)
            response = stream.send(pb.RunEpisodesRequest(result=valued))
        assert not response.HasField("value_request")
        tasks.append(response.task)
    return tasks


def send_as_batch(stream: RawStream, results: list[pb.EpisodeResult]) -> list[pb.Task]:
    """The results as EpisodeResults messages, as the proto says to: the answers cover a
    prefix of what was sent (all of it, or the results before one that needs values); a
    value request comes alone, and the rest is sent again, its first with its values."""
    tasks: list[pb.Task] = []
    pending = list(results)
    while pending:
        response = stream.send(pb.RunEpisodesRequest(results=pb.EpisodeResults(results=pending)))
        assert not response.HasField("task")
        if response.HasField("value_request"):
            assert not response.answers and response.episodes == 0  # alone
            pending[0] = with_values(pending[0], response.value_request)
            continue
        assert 0 < len(response.answers) <= len(pending)
        tasks.extend(answer.task for answer in response.answers)
        pending = pending[len(response.answers) :]
    return tasks


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[Any, Any, Path]]:
    db = tmp_path / "batches.db"
    with running_service(str(db)) as (_server, client):
        channel = grpc.insecure_channel(client.address)
        stub = pb_grpc.TeacherServiceStub(channel)
        stub.CreateClassroom(
            pb.CreateClassroomRequest(
                classroom_id=ROOM,
                task_space=pb.TaskSpace(names=["h", "s"], low=[0, 0], high=[3, 6]),
                reward_range=pb.RewardRange(low=0.0, high=1.0),
            ),
            timeout=10,
        )
        yield stub, client, db
        channel.close()


def add_student(client: Any, student: str, algorithm: str, hyperparameters: dict) -> None:
    client.add_student(ROOM, student, algorithm, seed=7, hyperparameters=hyperparameters)


def hold_copies(stub: Any, stream: RawStream, student: str) -> list[pb.Task]:
    """The stream's first task and COPIES - 1 more: what a vector env's copies run."""
    extra = [
        stub.SampleTask(pb.SampleTaskRequest(classroom_id=ROOM, student_id=student), timeout=10)
        for _ in range(COPIES - 1)
    ]
    return [stream.first.task, *extra]


@pytest.mark.parametrize(
    ("algorithm", "hyperparameters", "sp"),
    [("alp-gmm", FAST_ALP_GMM, False), ("self-paced", SP, True)],
    ids=["alp-gmm", "self-paced"],
)
def test_a_batch_is_applied_exactly_as_its_results_one_message_each(
    served: tuple[Any, Any, Path], algorithm: str, hyperparameters: dict, sp: bool
) -> None:
    stub, client, db = served
    add_student(client, "one", algorithm, hyperparameters)
    add_student(client, "many", algorithm, hyperparameters)
    one, many = RawStream(stub, "one"), RawStream(stub, "many")
    tasks_one, tasks_many = hold_copies(stub, one, "one"), hold_copies(stub, many, "many")
    for _ in range(30):  # 150 episodes: several refits (alp-gmm), updates (self-paced)
        assert [list(t.values) for t in tasks_one] == [list(t.values) for t in tasks_many]
        tasks_one = send_one_by_one(one, [result_of(t, sp) for t in tasks_one])
        tasks_many = send_as_batch(many, [result_of(t, sp) for t in tasks_many])
        # And a batch of one, beside a single result.
        tasks_one[0] = send_one_by_one(one, [result_of(tasks_one[0], sp)])[0]
        tasks_many[0] = send_as_batch(many, [result_of(tasks_many[0], sp)])[0]
    one.close()
    many.close()
    view_one, view_many = client.curriculum(ROOM, "one"), client.curriculum(ROOM, "many")
    assert same_state(view_one.state, view_many.state)
    assert view_one.tasks_issued == view_many.tasks_issued
    assert view_many.version >= 3  # the curriculum moved while batches were applied
    assert client.get_student(ROOM, "many").episodes == 30 * (COPIES + 1)
    with sqlite3.connect(db) as conn:
        rows = dict(conn.execute("SELECT student_key, COUNT(*) FROM events GROUP BY 1"))
    assert len(set(rows.values())) == 1  # the same durable log, row for row


def test_a_retried_batch_is_acknowledged_with_the_same_tasks_not_applied_again(
    served: tuple[Any, Any, Path],
) -> None:
    stub, client, _ = served
    add_student(client, "s", "alp-gmm", FAST_ALP_GMM)
    stream = RawStream(stub, "s")
    batch = pb.EpisodeResults(results=[result_of(t) for t in hold_copies(stub, stream, "s")])
    first = stream.send(pb.RunEpisodesRequest(results=batch))
    stream.close()
    again = RawStream(stub, "s")  # a reconnect re-sends what it had not seen answered
    retry = again.send(pb.RunEpisodesRequest(results=batch))
    again.close()
    assert [a.duplicate for a in first.answers] == [False] * COPIES
    assert [a.duplicate for a in retry.answers] == [True] * COPIES
    assert [a.task for a in retry.answers] == [a.task for a in first.answers]
    assert retry.episodes == first.episodes == COPIES
    assert client.get_student(ROOM, "s").episodes == COPIES


def test_a_refused_result_leaves_the_results_before_it_applied_and_durable(
    tmp_path: Path,
) -> None:
    db = str(tmp_path / "refused.db")
    with running_service(db) as (_, client):
        client.create_classroom(ROOM, [0, 0], [3, 6], reward_range=(0.0, 1.0))
        client.add_student(ROOM, "s", "random", seed=1)
        channel = grpc.insecure_channel(client.address)
        stub = pb_grpc.TeacherServiceStub(channel)
        stream = RawStream(stub, "s")
        held = hold_copies(stub, stream, "s")
        results = [result_of(t) for t in held[:2]]
        # A malformed id or a reward that is not finite is refused before anything is applied.
        for bad in [pb.EpisodeResult(task_id="t1-x", reward=0.5), result_of(held[2])]:
            if bad.task_id != "t1-x":
                bad.reward = float("nan")
            batch = pb.EpisodeResults(results=[*results, bad])
            with pytest.raises(grpc.RpcError) as malformed:
                RawStream(stub, "s").send(pb.RunEpisodesRequest(results=batch))
            assert malformed.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert client.get_student(ROOM, "s").episodes == 0
        never_issued = held[0].task_id.rsplit(".", 1)[0] + ".999"
        results.append(pb.EpisodeResult(task_id=never_issued, reward=0.5))
        with pytest.raises(grpc.RpcError) as refused:
            stream.send(pb.RunEpisodesRequest(results=pb.EpisodeResults(results=results)))
        assert refused.value.code() == grpc.StatusCode.NOT_FOUND
        assert "never issued" in (refused.value.details() or "")
        for bad, message in [([], "1 to 1,024"), ([results[0]] * 1025, "got 1,025")]:
            retry = RawStream(stub, "s")
            with pytest.raises(grpc.RpcError) as invalid:
                retry.send(pb.RunEpisodesRequest(results=pb.EpisodeResults(results=bad)))
            assert invalid.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert message in (invalid.value.details() or "")
        channel.close()
        assert client.get_student(ROOM, "s").episodes == 2
    assert MAX_RESULTS_PER_MESSAGE == 1024
    with running_service(db) as (_, client):  # restarted from the file
        assert client.get_student(ROOM, "s").episodes == 2


# -- the Python clients' report_many ----------------------------------------------------


def _run_copies(stream: Any, held: list[Any], rounds: int, sp: bool) -> list[list[float]]:
    """Drive COPIES held tasks for ``rounds`` rounds with ``stream.report_many``; every
    task the copies ran, in order."""
    ran = []
    for _ in range(rounds):
        ran.extend(task.values.tolist() for task in held)
        held = stream.report_many(
            [task.task_id for task in held],
            [0.0 if sp else reward_of(task.values) for task in held],
            steps=[1 + int(task.values[0] * 2) % 5 for task in held] if sp else None,
            initial_observations=[observation_of(task.values) for task in held] if sp else None,
        )
    return ran


def _run_one_by_one(stream: Any, held: list[Any], rounds: int, sp: bool) -> list[list[float]]:
    ran = []
    for _ in range(rounds):
        ran.extend(task.values.tolist() for task in held)
        held = [
            stream.report(
                task.task_id,
                0.0 if sp else reward_of(task.values),
                steps=1 + int(task.values[0] * 2) % 5 if sp else 0,
                initial_observation=observation_of(task.values) if sp else None,
            )
            for task in held
        ]
    return ran


@pytest.mark.parametrize(
    ("algorithm", "hyperparameters", "sp"),
    [("alp-gmm", FAST_ALP_GMM, False), ("self-paced", SP, True)],
    ids=["alp-gmm", "self-paced"],
)
def test_report_many_is_report_one_by_one(
    served: tuple[Any, Any, Path], algorithm: str, hyperparameters: dict, sp: bool
) -> None:
    """TeacherClient's EpisodeStream.report_many (the facade of the asyncio stream's)
    gives the tasks and the curriculum that as many report() calls give, value requests
    answered by the stream's value_fn."""
    _, client, _ = served
    ran = {}
    for student, drive in [("one", _run_one_by_one), ("many", _run_copies)]:
        add_student(client, student, algorithm, hyperparameters)
        with client.episodes(ROOM, student, value_fn=value_of) as stream:
            held = [stream.first()] + [client.sample_task(ROOM, student) for _ in range(3)]
            ran[student] = drive(stream, held, 25, sp)
            assert stream.last is not None  # the latest response (after a value round:
            # the answers to the episodes sent again with their values)
            assert (0 < len(stream.last.answers) <= COPIES) == (student == "many")
    assert ran["one"] == ran["many"]
    assert same_state(client.curriculum(ROOM, "one").state, client.curriculum(ROOM, "many").state)
    assert client.get_student(ROOM, "many").episodes == 25 * COPIES


def test_report_many_rides_out_a_server_restart(tmp_path: Path) -> None:
    """A kill -9 between two report_many calls: the next one reopens the stream to the
    restarted server and continues exactly (nothing lost, nothing applied twice)."""
    from teacher_service.client import TeacherClient
    from tests.teacher_service.test_service_restart import Serve

    db = tmp_path / "restart.db"
    server = Serve(db)
    port = server.address.rsplit(":", 1)[1]
    client = TeacherClient(server.address, retries=8, backoff_s=0.2)
    client.create_classroom(ROOM, [0, 0], [3, 6], reward_range=(0.0, 1.0))
    client.add_student(ROOM, "s", "alp-gmm", seed=3, hyperparameters=FAST_ALP_GMM)
    client.add_student(ROOM, "ref", "alp-gmm", seed=3, hyperparameters=FAST_ALP_GMM)
    reference = []
    with client.episodes(ROOM, "ref") as stream:
        held = [stream.first()] + [client.sample_task(ROOM, "ref") for _ in range(3)]
        reference = _run_copies(stream, held, 20, False)
    stream = client.episodes(ROOM, "s")
    held = [stream.first()] + [client.sample_task(ROOM, "s") for _ in range(3)]
    ran = _run_copies(stream, held, 10, False)
    held = [stream.last.answers[i].task for i in range(COPIES)]  # type: ignore[union-attr]
    server.kill9()
    server = Serve(db, f"127.0.0.1:{port}")
    try:
        from teacher_service import convert

        ran += _run_copies(stream, [convert.task_from_proto(t) for t in held], 10, False)
        stream.close()
        assert ran == reference
        assert client.get_student(ROOM, "s").episodes == 20 * COPIES
    finally:
        client.close()
        server.kill9()


def test_a_duplicate_whose_next_task_is_gone_gets_a_new_one_in_order(
    served: tuple[Any, Any, Path],
) -> None:
    """A batch re-sending an episode whose answer has since been reported gets a new
    task for it, drawn in its place in the batch: the tasks one message each would give."""
    stub, client, _ = served
    tasks = {}
    for student, send in [("one", send_one_by_one), ("many", send_as_batch)]:
        add_student(client, student, "alp-gmm", FAST_ALP_GMM)
        stream = RawStream(stub, student)
        first = stream.first.task
        (second,) = send_one_by_one(stream, [result_of(first)])
        (third,) = send_one_by_one(stream, [result_of(second)])  # first's answer, reported
        again = send(stream, [result_of(first), result_of(third)])
        stream.close()
        tasks[student] = [list(t.values) for t in again]
        assert len({t.task_id for t in again}) == 2
    assert tasks["one"] == tasks["many"]


def test_report_many_splits_more_episodes_than_one_message_holds(tmp_path: Path) -> None:
    from teacher_service.registry import Limits

    limits = Limits(max_outstanding_tasks=4 * MAX_RESULTS_PER_MESSAGE)
    with running_service(str(tmp_path / "many.db"), limits=limits) as (_server, client):
        client.create_classroom(ROOM, [0, 0], [3, 6], reward_range=(0.0, 1.0))
        client.add_student(ROOM, "s", "random", seed=1)
        count = MAX_RESULTS_PER_MESSAGE + 100
        held = [client.sample_task(ROOM, "s") for _ in range(count)]
        with client.episodes(ROOM, "s") as stream:
            nxt = stream.report_many([t.task_id for t in held], [0.5] * count)
        assert len(nxt) == count == client.get_student(ROOM, "s").episodes
