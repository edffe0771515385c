"""``classroom serve`` as a process: kill -9 mid-stream, restart, carry on exactly; SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from teacher_service.client import TeacherClient
from teacher_service.teachers import make_teacher

ROOT = Path(__file__).resolve().parents[2]
FAST = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}
LOW, HIGH, REWARDS = [0.0, 0.0], [3.0, 6.0], (0.0, 1.0)


def reward_of(task: np.ndarray) -> float:
    return float(np.exp(-((task[0] - 1.0) ** 2) - 0.3 * (task[1] - 3.0) ** 2))


class Serve:
    """A ``classroom serve`` subprocess on a loopback port."""

    def __init__(self, db: Path, address: str = "127.0.0.1:0") -> None:
        self.process = subprocess.Popen(
            [
                *(sys.executable, "-m", "orchestration.cli", "serve", "--db", str(db)),
                *("--address", address, "--grace", "2"),
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        assert self.process.stdout is not None
        deadline = time.monotonic() + 60
        line = ""
        while time.monotonic() < deadline:
            line = self.process.stdout.readline()
            if line.startswith("serving on ") or not line:
                break
        if not line.startswith("serving on "):
            self.process.kill()
            pytest.fail(f"server did not start: {line!r}")
        self.address = line.split()[2]

    def children(self) -> list[int]:
        """Pids of the server's direct children (its refit workers)."""
        pids = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == self.process.pid:
                pids.append(int(stat.parent.name))
        return pids

    def kill9(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)

    def terminate(self) -> tuple[int, str]:
        self.process.send_signal(signal.SIGTERM)
        out, _ = self.process.communicate(timeout=30)
        return self.process.returncode, out


def expected_tasks(algorithm: str, seed: int, n: int, prior=None, **hyper) -> list[list[float]]:
    teacher = make_teacher(algorithm, LOW, HIGH, seed, REWARDS, prior=prior, **hyper)
    tasks = []
    for _ in range(n):
        task = teacher.sample_task()
        teacher.update(task, reward_of(task))
        tasks.append(task.tolist())
    return tasks


def test_kill_9_mid_stream_then_restart_continues_exactly(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    server = Serve(db)
    address = server.address
    client = TeacherClient(address, timeout=30, retries=40, backoff_s=0.1)
    client.wait_ready(30)
    client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
    client.add_student("room", "alp", "alp-gmm", seed=1, hyperparameters=FAST)
    client.add_student("room", "rand", "random", seed=2)
    first = client.sample_task("room", "alp")
    seen: dict[str, list[list[float]]] = {"alp": [first.values.tolist()]}
    task = first
    for _ in range(45):
        ack = client.report_episode("room", "alp", task.task_id, reward_of(task.values), True)
        assert ack.next is not None
        task = ack.next
        seen["alp"].append(task.values.tolist())
    prior = client.export_prior("room", "alp")
    client.add_student(
        "room", "in", "in-t", seed=3, prior_from="alp", hyperparameters={"update_rate": 10}
    )

    total = 160
    progress = {"rand": 0, "in": 0}
    errors: list[BaseException] = []

    def train(student: str) -> None:
        try:
            own = TeacherClient(address, timeout=30, retries=40, backoff_s=0.1)
            with own.episodes("room", student, stream_timeout=120) as stream:
                t = stream.first()
                seen[student] = [t.values.tolist()]
                for _ in range(total - 1):
                    t = stream.report(t.task_id, reward_of(t.values))
                    seen[student].append(t.values.tolist())
                    progress[student] += 1
            own.close()
        except BaseException as error:  # surfaced by the main thread
            errors.append(error)

    threads = [threading.Thread(target=train, args=(s,)) for s in progress]
    for thread in threads:
        thread.start()
    deadline = time.monotonic() + 60
    while min(progress.values()) < 50 and time.monotonic() < deadline and not errors:
        time.sleep(0.01)
    workers = server.children()
    assert workers, "classroom serve starts a refit worker by default"
    server.kill9()  # mid-stream: both students have a report in flight or about to be
    server = Serve(db, address)
    # The killed server's refit workers notice and exit instead of lingering forever.
    deadline = time.monotonic() + 20
    while any(Path(f"/proc/{pid}").exists() for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = [pid for pid in workers if Path(f"/proc/{pid}/stat").exists()]
    zombies = [
        p for p in alive if Path(f"/proc/{p}/stat").read_text().split(")")[1].split()[0] == "Z"
    ]
    assert alive == zombies, f"refit workers outlived the killed server: {alive}"
    for thread in threads:
        thread.join(120)
    assert not errors, errors
    assert all(not t.is_alive() for t in threads)

    # The unary student survived too: its task in hand is still outstanding.
    ack = client.report_episode("room", "alp", task.task_id, reward_of(task.values), True)
    assert not ack.duplicate and ack.next is not None
    seen["alp"].append(ack.next.values.tolist())
    assert seen["alp"] == expected_tasks("alp-gmm", 1, 47, **FAST)
    assert seen["rand"] == expected_tasks("random", 2, total)
    assert seen["in"] == expected_tasks("in-t", 3, total, prior=prior, update_rate=10)
    client.close()
    code, out = server.terminate()
    assert code == 0 and "stopped" in out


def test_sigterm_drains_persists_and_exits_zero(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    server = Serve(db)
    with TeacherClient(server.address, timeout=30) as client:
        client.wait_ready(30)
        client.create_classroom("room", LOW, HIGH)
        client.add_student("room", "r", "random", seed=9)
        task = client.sample_task("room", "r")
        client.report_episode("room", "r", task.task_id, 1.0)
    code, out = server.terminate()
    assert code == 0, out
    assert "shutting down" in out and "stopped" in out
    server = Serve(db)
    with TeacherClient(server.address, timeout=30) as client:
        student = client.get_student("room", "r")
        assert (student.episodes, student.tasks_issued) == (1, 1)
    server.terminate()


def _streams_across_sigterm(db: Path, fast: int, slow: int) -> dict[str, list[str]]:
    """Raw grpc.aio episode streams (``fast`` ones reporting back to back, ``slow`` ones
    pausing 3 s between reports, as workers running episodes) and two watches on a
    ``classroom serve`` that gets SIGTERM mid-way; each call's final status code."""
    import asyncio

    import grpc

    from teacher_service.api import teacher_pb2 as pb
    from teacher_service.api import teacher_pb2_grpc as pb_grpc

    server = Serve(db)
    ended: dict[str, list[str]] = {"fast": [], "slow": [], "watch": [], "raised": []}

    async def run() -> None:
        async with grpc.aio.insecure_channel(server.address) as channel:
            stub = pb_grpc.TeacherServiceStub(channel)
            await stub.CreateClassroom(
                pb.CreateClassroomRequest(
                    classroom_id="c", task_space=pb.TaskSpace(low=[0, 0], high=[1, 1])
                ),
                timeout=30,
            )
            for i in range(fast + slow):
                await stub.AddStudent(
                    pb.AddStudentRequest(
                        classroom_id="c",
                        student_id=f"s{i}",
                        teacher=pb.TeacherSpec(algorithm="random", seed=i),
                    ),
                    timeout=30,
                )
            reports = 0
            busy = asyncio.Event()

            async def stream(i: int, pause: float) -> None:
                call = stub.RunEpisodes(timeout=60)
                opening = pb.RunEpisodesRequest.Open(
                    classroom_id="c", student_id=f"s{i}", first_task=True
                )
                try:
                    await call.write(pb.RunEpisodesRequest(open=opening))
                    answer = await call.read()
                    for _ in range(100_000):  # bounded: the SIGTERM comes within seconds
                        await asyncio.sleep(pause)
                        result = pb.EpisodeResult(task_id=answer.task.task_id, reward=0.5)
                        await call.write(pb.RunEpisodesRequest(result=result))
                        answer = await call.read()
                        nonlocal reports
                        reports += 1
                        if reports > 20 * fast:
                            busy.set()
                except grpc.aio.AioRpcError as error:
                    ended["raised"].append(error.code().name)
                except asyncio.InvalidStateError:
                    pass  # a write after the call ended: its status says why
                ended["slow" if pause else "fast"].append((await call.code()).name)

            async def watch(i: int) -> None:
                call = stub.WatchCurriculum(
                    pb.WatchCurriculumRequest(classroom_id="c", student_id=f"s{i}"), timeout=60
                )
                try:
                    async for _ in call:
                        pass
                except grpc.aio.AioRpcError:
                    pass
                ended["watch"].append((await call.code()).name)

            tasks = [asyncio.create_task(stream(i, 0.0)) for i in range(fast)]
            tasks += [asyncio.create_task(stream(fast + i, 3.0)) for i in range(slow)]
            tasks += [asyncio.create_task(watch(i)) for i in range(2)]
            await asyncio.wait_for(busy.wait(), 60)
            await asyncio.sleep(0.5)  # the slow streams are mid-episode now
            server.process.send_signal(signal.SIGTERM)
            await asyncio.wait_for(asyncio.gather(*tasks), 60)

    try:
        asyncio.run(run())
        out, _ = server.process.communicate(timeout=60)  # it got its SIGTERM in run()
    finally:
        if server.process.poll() is None:
            server.process.kill()
            server.process.wait(30)
    assert server.process.returncode == 0, out
    return ended


def test_sigterm_ends_every_stream_with_unavailable(tmp_path: Path) -> None:
    """Raw grpc.aio streams, no client library: at SIGTERM every one ends UNAVAILABLE, so
    that any client retries. 2-7% of them (here up to 80%) used to end INTERNAL ('Internal
    error from Core'): the server ended a stream while its client was writing the next
    report, and grpc failed that write on the client's side instead of showing the
    status. A stream is now ended in answer to its client's next message."""
    for round_ in range(2):
        ended = _streams_across_sigterm(tmp_path / f"s{round_}.db", fast=30, slow=3)
        assert ended["fast"] == ["UNAVAILABLE"] * 30, ended
        assert ended["slow"] == ["UNAVAILABLE"] * 3, ended
        assert ended["watch"] == ["UNAVAILABLE"] * 2, ended
        assert set(ended["raised"]) <= {"UNAVAILABLE"}, ended
