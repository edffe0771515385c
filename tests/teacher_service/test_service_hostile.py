"""The service under a hostile but fair user: ids, abandoned tasks, idle streams, two owners.

Each test reproduces one failure that a fault-injection pass against ``classroom serve``
found (loopback only), through the public gRPC surface.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.registry import Limits
from teacher_service.server import create_server

C = grpc.StatusCode
ROOM = "room"
# Written before the fixes, which land with the server redesign (issue 13's structure).
PENDING = pytest.mark.xfail(strict=True, reason="issue 16: not fixed yet")


def _classroom(stub: Any, classroom_id: str = ROOM) -> Any:
    return stub.CreateClassroom(
        pb.CreateClassroomRequest(
            classroom_id=classroom_id, task_space=pb.TaskSpace(low=[0, 0], high=[3, 6])
        ),
        timeout=5,
    )


def _student(stub: Any, student_id: str, classroom_id: str = ROOM) -> Any:
    return stub.AddStudent(
        pb.AddStudentRequest(
            classroom_id=classroom_id,
            student_id=student_id,
            teacher=pb.TeacherSpec(algorithm="random", seed=1),
        ),
        timeout=5,
    )


def _refused(call: Any, request: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call(request, timeout=5)
    return info.value.code(), info.value.details()


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[Any, Any, Path]]:
    db = tmp_path / "t.db"
    server, port = create_server(
        "127.0.0.1:0", db=str(db), limits=Limits(max_outstanding_tasks=4), max_workers=8
    )
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.TeacherServiceStub(channel)
    _classroom(stub)
    _student(stub, "s")
    yield stub, channel, db
    channel.close()
    server.stop(0.5)


# -- ids --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        "c\n",
        "a" * 128 + "\n",
        "\nc",
        "c\r\n",
    ],
)
def test_ids_must_match_in_full(served: tuple[Any, Any, Path], bad: str) -> None:
    stub, _, _ = served
    code, details = _refused(
        stub.CreateClassroom,
        pb.CreateClassroomRequest(
            classroom_id=bad, task_space=pb.TaskSpace(low=[0, 0], high=[3, 6])
        ),
    )
    assert code == C.INVALID_ARGUMENT and "classroom id" in details
    code, details = _refused(
        stub.AddStudent,
        pb.AddStudentRequest(
            classroom_id=ROOM, student_id=bad, teacher=pb.TeacherSpec(algorithm="random")
        ),
    )
    assert code == C.INVALID_ARGUMENT and "student id" in details
    code, _ = _refused(
        stub.SampleTask, pb.SampleTaskRequest(classroom_id=ROOM, student_id="s", request_id=bad)
    )
    assert code == C.INVALID_ARGUMENT
    listed = stub.ListClassrooms(pb.ListClassroomsRequest(), timeout=5)
    assert [c.classroom_id for c in listed.classrooms] == [ROOM]


def test_errors_do_not_repeat_a_huge_id(served: tuple[Any, Any, Path]) -> None:
    stub, _, _ = served
    huge = "x" * 10_000
    for call, request in [
        (
            stub.CreateClassroom,
            pb.CreateClassroomRequest(
                classroom_id=huge, task_space=pb.TaskSpace(low=[0], high=[1])
            ),
        ),
        (stub.GetClassroom, pb.GetClassroomRequest(classroom_id=huge)),
        (stub.GetStudent, pb.GetStudentRequest(classroom_id=ROOM, student_id=huge)),
        (stub.SampleTask, pb.SampleTaskRequest(classroom_id=huge, student_id="s")),
    ]:
        code, details = _refused(call, request)
        assert code == C.INVALID_ARGUMENT
        assert len(details) < 400, details[:500]


# -- abandoned tasks --------------------------------------------------------------------


def _first_task_then_drop(stub: Any) -> str:
    """Open an episode stream, take its first task, and walk away (a crashing worker)."""
    requests: list[pb.RunEpisodesRequest] = [
        pb.RunEpisodesRequest(
            open=pb.RunEpisodesRequest.Open(classroom_id=ROOM, student_id="s", first_task=True)
        )
    ]
    release = threading.Event()

    def generate() -> Iterator[pb.RunEpisodesRequest]:
        yield from requests
        release.wait(10)

    call = stub.RunEpisodes(generate(), timeout=10)
    first = next(call)
    call.cancel()
    release.set()
    return str(first.task.task_id)


def _report(stub: Any, task_id: str, next_task: bool = False) -> Any:
    return stub.ReportEpisode(
        pb.ReportEpisodeRequest(
            classroom_id=ROOM,
            student_id="s",
            result=pb.EpisodeResult(task_id=task_id, reward=0.5),
            next_task=next_task,
        ),
        timeout=5,
    )


def test_abandoned_tasks_expire_oldest_first_and_the_student_stays_usable(
    served: tuple[Any, Any, Path],
) -> None:
    stub, _, _ = served
    abandoned = [_first_task_then_drop(stub) for _ in range(10)]  # limit: 4 outstanding
    student = stub.GetStudent(pb.GetStudentRequest(classroom_id=ROOM, student_id="s"), timeout=5)
    assert student.outstanding_tasks == 4
    # The student still gets tasks, and its recent tasks can still be reported.
    fresh = stub.SampleTask(pb.SampleTaskRequest(classroom_id=ROOM, student_id="s"), timeout=5)
    assert not _report(stub, fresh.task_id).duplicate
    assert not _report(stub, abandoned[-1]).duplicate
    # A late report of an expired task says so; it is not taken for a duplicate.
    code, details = _refused(
        stub.ReportEpisode,
        pb.ReportEpisodeRequest(
            classroom_id=ROOM,
            student_id="s",
            result=pb.EpisodeResult(task_id=abandoned[0], reward=0.5),
        ),
    )
    assert code == C.FAILED_PRECONDITION
    assert "expired" in details and abandoned[0] in details
    student = stub.GetStudent(pb.GetStudentRequest(classroom_id=ROOM, student_id="s"), timeout=5)
    assert student.episodes == 2


def test_task_expiry_replays_exactly_after_a_restart(tmp_path: Path) -> None:
    db = tmp_path / "t.db"
    seen: list[tuple[int, int, grpc.StatusCode]] = []
    first = ""
    for attempt in range(2):
        server, port = create_server(
            "127.0.0.1:0", db=str(db), limits=Limits(max_outstanding_tasks=4)
        )
        server.start()
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = pb_grpc.TeacherServiceStub(channel)
            if attempt == 0:
                _classroom(stub)
                _student(stub, "s")
                sample = pb.SampleTaskRequest(classroom_id=ROOM, student_id="s")
                issued = [stub.SampleTask(sample, timeout=5).task_id for _ in range(7)]
                first = issued[0]
            student = stub.GetStudent(
                pb.GetStudentRequest(classroom_id=ROOM, student_id="s"), timeout=5
            )
            late = pb.ReportEpisodeRequest(
                classroom_id=ROOM, student_id="s", result=pb.EpisodeResult(task_id=first)
            )
            code, _ = _refused(stub.ReportEpisode, late)
            seen.append((student.outstanding_tasks, student.tasks_issued, code))
        server.stop(0.5)
    assert seen[0] == seen[1] == (4, 7, C.FAILED_PRECONDITION)


# -- idle streams -----------------------------------------------------------------------


def _idle_stream(stub: Any, hold: threading.Event) -> Any:
    """A RunEpisodes call that never sends its ``open``."""

    def generate() -> Iterator[pb.RunEpisodesRequest]:
        hold.wait(60)
        return
        yield  # a generator that sends nothing

    return stub.RunEpisodes(generate(), timeout=60)


def test_health_and_unary_calls_answer_when_idle_streams_fill_the_server(
    served: tuple[Any, Any, Path],
) -> None:
    stub, channel, _ = served
    hold = threading.Event()
    streams = [_idle_stream(stub, hold) for _ in range(12)]  # max_workers = 8
    try:
        health = health_pb2_grpc.HealthStub(channel)
        answer = health.Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert answer.status == health_pb2.HealthCheckResponse.SERVING
        listed = stub.ListClassrooms(pb.ListClassroomsRequest(), timeout=5)
        assert [c.classroom_id for c in listed.classrooms] == [ROOM]
        # The streams beyond the limit are refused, with a reason.
        refused = []
        for call in streams:
            try:
                next(call)
            except grpc.RpcError as error:
                if error.code() == C.RESOURCE_EXHAUSTED:
                    refused.append(error.details())
            except StopIteration:
                pass
        assert len(refused) >= 4 and "stream" in refused[0]
    finally:
        hold.set()
        for call in streams:
            call.cancel()


def test_streams_that_never_open_do_not_hold_a_shutdown(tmp_path: Path) -> None:
    server, port = create_server("127.0.0.1:0", db=str(tmp_path / "t.db"))
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.TeacherServiceStub(channel)
    hold = threading.Event()
    streams = [_idle_stream(stub, hold) for _ in range(3)]
    health = health_pb2_grpc.HealthStub(channel)
    health.Check(health_pb2.HealthCheckRequest(), timeout=5)
    stopper = threading.Thread(target=server.stop, args=(120.0,))
    stopper.start()
    stopper.join(timeout=30)  # far below the 120 s grace
    stopped = not stopper.is_alive()
    hold.set()
    for call in streams:
        call.cancel()
    channel.close()
    stopper.join()
    assert stopped, "unopened streams held the shutdown for the whole grace period"


def _opened_stream(stub: Any, hold: threading.Event) -> Any:
    """A RunEpisodes call that opens (with a first task) and then waits for ``hold``."""

    def generate() -> Iterator[pb.RunEpisodesRequest]:
        yield pb.RunEpisodesRequest(
            open=pb.RunEpisodesRequest.Open(classroom_id=ROOM, student_id="s", first_task=True)
        )
        hold.wait(60)

    return stub.RunEpisodes(generate(), timeout=60)


def test_a_stream_that_never_opens_ends_at_the_open_timeout_and_gives_its_slot_back(
    tmp_path: Path,
) -> None:
    server, port = create_server(
        "127.0.0.1:0", db=str(tmp_path / "t.db"), max_workers=1, open_timeout_s=0.5
    )
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.TeacherServiceStub(channel)
    hold = threading.Event()
    try:
        _classroom(stub)
        _student(stub, "s")
        idle = _idle_stream(stub, hold)
        with pytest.raises(grpc.RpcError) as info:
            next(idle)  # far before the call's own 60 s deadline
        assert info.value.code() == C.DEADLINE_EXCEEDED
        assert "no 'open' within 0.5 s" in info.value.details()
        # Its one slot is free again: an opened stream gets its task, and while it is
        # open, one more stream is refused naming the limit.
        opened = _opened_stream(stub, hold)
        assert next(opened).task.task_id
        with pytest.raises(grpc.RpcError) as info:
            next(_opened_stream(stub, hold))
        assert info.value.code() == C.RESOURCE_EXHAUSTED
        assert "all 1 stream slots are in use" in info.value.details()
        # A stream the client cancels gives its slot back too.
        opened.cancel()
        for _ in range(100):
            again = _opened_stream(stub, hold)
            try:
                assert next(again).task.task_id
                break
            except grpc.RpcError as error:
                assert error.code() == C.RESOURCE_EXHAUSTED
                threading.Event().wait(0.1)
        else:
            pytest.fail("a cancelled stream kept its slot")
        again.cancel()
    finally:
        hold.set()
        channel.close()
        server.stop(0.5)


def test_a_watch_takes_a_stream_slot_and_does_not_hold_a_shutdown(tmp_path: Path) -> None:
    server, port = create_server("127.0.0.1:0", db=str(tmp_path / "t.db"), max_workers=1)
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    stub = pb_grpc.TeacherServiceStub(channel)
    hold = threading.Event()
    try:
        _classroom(stub)
        _student(stub, "s")
        watch = stub.WatchCurriculum(
            pb.WatchCurriculumRequest(classroom_id=ROOM, student_id="s"), timeout=60
        )
        next(watch)  # the current curriculum: the watch is open, waiting for a change
        with pytest.raises(grpc.RpcError) as info:
            next(_opened_stream(stub, hold))
        assert info.value.code() == C.RESOURCE_EXHAUSTED
        assert "all 1 stream slots are in use" in info.value.details()
        health = health_pb2_grpc.HealthStub(channel)
        answer = health.Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert answer.status == health_pb2.HealthCheckResponse.SERVING
        stopper = threading.Thread(target=server.stop, args=(120.0,))
        stopper.start()
        stopper.join(timeout=30)  # far below the 120 s grace
        stopped = not stopper.is_alive()
        with pytest.raises(grpc.RpcError) as info:
            list(watch)  # the watch ended with UNAVAILABLE: its client watches the next server
        assert info.value.code() == C.UNAVAILABLE
    finally:
        hold.set()
        channel.close()
        server.stop(0.5)
    assert stopped, "an idle watch held the shutdown for the whole grace period"


# -- a damaged student stays alone ------------------------------------------------------


def _serve_db(db: Path) -> tuple[Any, Any, Any, int]:
    server, port = create_server("127.0.0.1:0", db=str(db), limits=Limits(snapshot_every=4))
    server.start()
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    return server, channel, pb_grpc.TeacherServiceStub(channel), port


def test_a_damaged_student_is_listed_as_unavailable_and_the_others_are_served(
    tmp_path: Path,
) -> None:
    import sqlite3

    db = tmp_path / "t.db"
    server, channel, stub, _ = _serve_db(db)
    _classroom(stub)
    for sid in ("log", "snapshot", "spec", "fine"):
        _student(stub, sid)
        task = stub.SampleTask(pb.SampleTaskRequest(classroom_id=ROOM, student_id=sid), timeout=5)
        for _ in range(7):  # snapshots (every 4 events) at 5, 9, 13; 14 and 15 replay
            task = stub.ReportEpisode(
                pb.ReportEpisodeRequest(
                    classroom_id=ROOM,
                    student_id=sid,
                    result=pb.EpisodeResult(task_id=task.task_id, reward=0.5),
                    next_task=True,
                ),
                timeout=5,
            ).next
    channel.close()
    server.stop(0.5)

    with sqlite3.connect(db) as connection:
        keys = dict(connection.execute("SELECT student_id, student_key FROM students"))
        # The latest event, after the snapshot: a restore replays it.
        damaged = connection.execute(
            "UPDATE events SET task = x'00' WHERE student_key = ? AND seq = "
            "(SELECT MAX(seq) FROM events WHERE student_key = ?) AND seq > "
            "(SELECT seq FROM snapshots WHERE student_key = ?)",
            (keys["log"], keys["log"], keys["log"]),
        )
        assert damaged.rowcount == 1
        connection.execute(
            "UPDATE snapshots SET state = x'0011' WHERE student_key = ?", (keys["snapshot"],)
        )
        connection.execute("UPDATE students SET spec = '{' WHERE student_key = ?", (keys["spec"],))
    connection.close()

    server, channel, stub, port = _serve_db(db)
    try:
        listed = stub.ListClassrooms(pb.ListClassroomsRequest(), timeout=10)
        students = {s.student_id: s for s in listed.classrooms[0].students}
        assert set(students) == {"log", "snapshot", "spec", "fine"}
        assert students["fine"].unavailable == ""
        for sid in ("log", "snapshot", "spec"):
            assert students[sid].unavailable, sid
        room = stub.GetClassroom(pb.GetClassroomRequest(classroom_id=ROOM), timeout=10)
        assert len(room.students) == 4
        for sid in ("log", "snapshot", "spec"):
            code, details = _refused(
                stub.SampleTask, pb.SampleTaskRequest(classroom_id=ROOM, student_id=sid)
            )
            assert code == C.DATA_LOSS and details == students[sid].unavailable
            code, _ = _refused(
                stub.GetCurriculumState,
                pb.GetCurriculumStateRequest(classroom_id=ROOM, student_id=sid),
            )
            assert code == C.DATA_LOSS
            for call, request in (
                (
                    stub.ReportEpisode,
                    pb.ReportEpisodeRequest(
                        classroom_id=ROOM,
                        student_id=sid,
                        result=pb.EpisodeResult(task_id="t1.0", reward=0.5),
                    ),
                ),
                (stub.ExportPrior, pb.ExportPriorRequest(classroom_id=ROOM, student_id=sid)),
                (
                    lambda r, timeout: list(stub.WatchCurriculum(r, timeout=timeout)),
                    pb.WatchCurriculumRequest(classroom_id=ROOM, student_id=sid),
                ),
                (
                    lambda r, timeout: list(stub.RunEpisodes(iter([r]), timeout=timeout)),
                    pb.RunEpisodesRequest(
                        open=pb.RunEpisodesRequest.Open(
                            classroom_id=ROOM, student_id=sid, first_task=True
                        )
                    ),
                ),
            ):
                assert _refused(call, request) == (C.DATA_LOSS, students[sid].unavailable)
            got = stub.GetStudent(pb.GetStudentRequest(classroom_id=ROOM, student_id=sid))
            assert got.unavailable == students[sid].unavailable  # listed, not refused
        fine = stub.SampleTask(
            pb.SampleTaskRequest(classroom_id=ROOM, student_id="fine"), timeout=5
        )
        assert fine.task_id
        status = subprocess.run(
            [sys.executable, "-m", "orchestration.cli", "status", "--address", f"127.0.0.1:{port}"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert status.returncode == 0, status.stderr
        assert "unavailable" in status.stdout and "fine" in status.stdout
        as_json = subprocess.run(
            [
                sys.executable,
                *("-m", "orchestration.cli", "status", ROOM, "--json"),
                f"--address=127.0.0.1:{port}",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert as_json.returncode == 0, as_json.stderr
        reported = {s["student"]: s["unavailable"] for s in json.loads(as_json.stdout)["students"]}
        assert reported == {sid: students[sid].unavailable for sid in students}
    finally:
        channel.close()
        server.stop(0.5)
