"""Many students at once; one student's refit does not stall the others."""

from __future__ import annotations

import threading
import time

import numpy as np

from teacher_service.client import TeacherClient
from teacher_service.teachers import make_teacher
from teacher_service.testing import running_service

FAST = {"fit_rate": 25, "max_components": 3, "em_max_iter": 20}


def reward_of(task: np.ndarray) -> float:
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


def test_many_concurrent_streams_stay_deterministic() -> None:
    n_students, episodes = 100, 30
    with running_service() as (_, client):
        address = client.address
        client.create_classroom("room", [0, 0], [3, 6], reward_range=(0, 1))
        for i in range(n_students):
            client.add_student("room", f"s{i}", "alp-gmm", seed=i, hyperparameters=FAST)
        seen: dict[int, list[list[float]]] = {}
        errors: list[BaseException] = []

        def train(i: int) -> None:
            try:
                with TeacherClient(address) as own, own.episodes("room", f"s{i}") as stream:
                    task = stream.first()
                    tasks = [task.values.tolist()]
                    for _ in range(episodes - 1):
                        task = stream.report(task.task_id, reward_of(task.values))
                        tasks.append(task.values.tolist())
                    seen[i] = tasks
            except BaseException as error:
                errors.append(error)

        threads = [threading.Thread(target=train, args=(i,)) for i in range(n_students)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(120)
        assert not errors, errors[:3]
        for i in range(n_students):
            local = make_teacher("alp-gmm", [0, 0], [3, 6], seed=i, reward_range=(0, 1), **FAST)
            expected = []
            for _ in range(episodes):
                task = local.sample_task()
                expected.append(task.tolist())
                local.update(task, reward_of(task))
            assert seen[i] == expected


def test_a_long_refit_does_not_stall_another_student() -> None:
    """Student A's refit (one big fit) runs while student B keeps getting answers."""
    big = {"fit_rate": 1500, "max_components": 10, "em_max_iter": 300}
    with running_service() as (_, client):
        client.create_classroom("room", [0, 0], [3, 6], reward_range=(0, 1))
        client.add_student("room", "a", "alp-gmm", seed=1, hyperparameters=big)
        client.add_student("room", "b", "random", seed=2)
        task = client.sample_task("room", "a")
        for _ in range(1499):  # up to just before A's refit
            ack = client.report_episode("room", "a", task.task_id, reward_of(task.values), True)
            assert ack.next is not None
            task = ack.next
        refit_done = threading.Event()
        refit_time: list[float] = []

        def refit() -> None:
            t0 = time.perf_counter()
            ack = client.report_episode("room", "a", task.task_id, reward_of(task.values), True)
            refit_time.append(time.perf_counter() - t0)
            assert ack.curriculum_changed
            refit_done.set()

        thread = threading.Thread(target=refit)
        b_latencies = []
        with client.episodes("room", "b") as stream:
            b_task = stream.first()
            thread.start()
            while not refit_done.is_set():
                t0 = time.perf_counter()
                b_task = stream.report(b_task.task_id, 0.5)
                b_latencies.append(time.perf_counter() - t0)
        thread.join()
        # B was served all along: many answers came while A's one report was refitting.
        assert len(b_latencies) >= 10, (refit_time, len(b_latencies))


def test_refits_in_worker_processes_give_the_same_curriculum() -> None:
    """With refit_workers, each refit runs in another process: bit-for-bit the same tasks."""
    with running_service(refit_workers=1) as (_, client):
        client.create_classroom("room", [0, 0], [3, 6], reward_range=(0, 1))
        client.add_student("room", "alp", "alp-gmm", seed=3, hyperparameters=FAST)
        with client.episodes("room", "alp") as stream:
            task = stream.first()
            for _ in range(60):
                task = stream.report(task.task_id, reward_of(task.values))
        prior = client.export_prior("room", "alp")
        client.add_student("room", "again", "again-p", seed=4, prior=prior, hyperparameters=FAST)
        seen = []
        with client.episodes("room", "again") as stream:
            task = stream.first()
            for _ in range(60):
                seen.append(task.values.tolist())
                task = stream.report(task.task_id, reward_of(task.values))
        local = make_teacher(
            "again-p", [0, 0], [3, 6], seed=4, reward_range=(0, 1), prior=prior, **FAST
        )
        expected = []
        for _ in range(60):
            t = local.sample_task()
            expected.append(t.tolist())
            local.update(t, reward_of(t))
        assert seen == expected
        assert client.curriculum("room", "again").state == local.curriculum_state()


def test_shutdown_ends_idle_episode_streams_with_unavailable(tmp_path) -> None:
    """A stream waiting for its student's next report does not hold the drain for the
    whole grace period: it ends UNAVAILABLE (clients re-open it to the next server), and
    every report answered before is durable."""
    import queue

    import grpc

    from teacher_service.api import teacher_pb2 as pb
    from teacher_service.server import create_server

    db = str(tmp_path / "teacher.db")
    server, port = create_server("127.0.0.1:0", db=db)
    server.start()
    with TeacherClient(f"127.0.0.1:{port}") as client:
        client.create_classroom("room", [0, 0], [3, 6])
        client.add_student("room", "s", "alp-gmm", seed=1)
        requests: queue.SimpleQueue = queue.SimpleQueue()
        opening = pb.RunEpisodesRequest.Open(classroom_id="room", student_id="s", first_task=True)
        requests.put(pb.RunEpisodesRequest(open=opening))
        responses = client._stub.RunEpisodes(iter(requests.get, None), timeout=60)
        task = next(responses).task
        result = pb.EpisodeResult(task_id=task.task_id, reward=1.0)
        requests.put(pb.RunEpisodesRequest(result=result))
        assert next(responses).episodes == 1
        stopper = threading.Thread(target=server.stop, kwargs={"grace": 60.0})
        stopper.start()  # the stream is idle now: the student "runs its episode"
        try:
            next(responses)
            raise AssertionError("the stream should have ended")
        except grpc.RpcError as error:
            assert error.code() == grpc.StatusCode.UNAVAILABLE
            assert "shutting down" in (error.details() or "")
        finally:
            requests.put(None)
        stopper.join()
    again, port = create_server("127.0.0.1:0", db=db)
    again.start()
    with TeacherClient(f"127.0.0.1:{port}") as client:
        assert client.get_student("room", "s").episodes == 1
    again.stop(grace=1.0)
