"""Message sizes (issue 26): what the service accepts fits in what it can send back, a
request larger than its method can legally be is refused unread and costs no memory,
and no error message repeats a huge input."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import pytest

from teacher_service.api import teacher_pb2 as pb
from teacher_service.api import teacher_pb2_grpc as pb_grpc
from teacher_service.errors import MAX_DETAILS_BYTES, status_for
from teacher_service.models import AssessmentPlan
from teacher_service.registry import Limits
from teacher_service.registry.limits import MAX_KINDS, max_pretest_tasks, plan_bytes
from teacher_service.server import create_server, request_limits
from teacher_service.testing import running_service
from tests.teacher_service.classroom_helpers import (
    ELDER_EPISODES,
    FAST,
    HIGH,
    LOW,
    PRETRAIN,
    REWARDS,
    drive,
    toy,
)
from tests.teacher_service.test_service_restart import Serve

C = grpc.StatusCode
SMALL = 64 * 1024  # a message limit that small pre-tests reach


def _refused(call: Any, request: Any, timeout: float = 30) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call(request, timeout=timeout)
    return info.value.code(), info.value.details()


@pytest.fixture
def stub() -> Iterator[Any]:
    server, port = create_server("127.0.0.1:0")
    server.start()
    channel = grpc.insecure_channel(
        f"127.0.0.1:{port}", options=[("grpc.max_send_message_length", 64 << 20)]
    )
    stub = pb_grpc.TeacherServiceStub(channel)
    stub.CreateClassroom(
        pb.CreateClassroomRequest(
            classroom_id="room", task_space=pb.TaskSpace(low=[0, 0], high=[1, 1])
        ),
        timeout=10,
    )
    yield stub
    channel.close()
    server.stop(0.5)


# -- the limits themselves ----------------------------------------------------------------


@pytest.mark.parametrize("limit", [SMALL, 1024 * 1024])
@pytest.mark.parametrize("dim", [1, 2, 3, 5])
def test_the_largest_accepted_plan_fits_in_one_message(limit: int, dim: int) -> None:
    """The bound is not a guess: the biggest plan it admits, with both assessments at the
    largest episode counts, serialises below the limit, and one task more would not."""
    tasks = max_pretest_tasks(dim, limit)
    big = 2**64 - 1
    plan = pb.AssessmentPlan(
        pretest_grid=2**32 - 1,
        pretrain_episodes=big,
        join_pool=True,
        kind="k" * 64,
        tasks=[-1.0] * (tasks * dim),
        task_count=tasks,
        taken=[
            pb.Assessment(kind=k, episode=big, returns=[-1.0] * tasks)
            for k in (pb.PRETEST, pb.FINAL)
        ],
    )
    assert plan.ByteSize() <= plan_bytes(tasks, dim) <= limit
    assert plan_bytes(tasks + 1, dim) > limit
    member = pb.PoolMember(
        student_id="x" * 128, kind="k" * 64, pretest=[-1.0] * tasks, final=[-1.0] * tasks
    )
    assert member.ByteSize() < plan.ByteSize()


def test_request_limits_admit_the_largest_legal_requests() -> None:
    limits = Limits()
    most = request_limits(limits)
    dims = limits.max_dimensions
    report = pb.ReportEpisodeRequest(
        classroom_id="c" * 128,
        student_id="s" * 128,
        result=pb.EpisodeResult(task_id="t" + "9" * 18 + "." + "9" * 18, task=[0.1] * dims),
        next_task=True,
    )
    assert report.ByteSize() < most["ReportEpisode"]
    assert most["SampleTask"] == most["GetStudent"] == 64 * 1024
    assessment = pb.ReportAssessmentRequest(
        classroom_id="c" * 128,
        student_id="s" * 128,
        assessment=pb.Assessment(
            kind=pb.FINAL, episode=2**64 - 1, returns=[0.1] * max_pretest_tasks(1, 16 << 20)
        ),
    )
    assert assessment.ByteSize() < most["ReportAssessment"] < limits.max_message_bytes
    assert "AddStudent" not in most  # an uploaded prior: the message limit alone


# -- issue 26 item 2: refused requests cost no memory ------------------------------------


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_repeated_oversize_requests_leave_the_server_memory_flat(tmp_path: Path) -> None:
    """20 sequential and 2 rounds of 8 concurrent 15 MB ReportEpisode requests (the
    probe's: refused, they used to take the server from 130 MB to 2 GB and keep it), then
    10 GetStudent requests of 15 MB: each refused naming its limit (the ReportEpisode ones
    unread, or, where a report may carry that much, before its values are converted),
    and the server's RSS grows by less than 100 MB."""
    server = Serve(tmp_path / "t.db")
    try:
        channel = grpc.insecure_channel(
            server.address, options=[("grpc.max_send_message_length", 64 << 20)]
        )
        stub = pb_grpc.TeacherServiceStub(channel)
        stub.CreateClassroom(
            pb.CreateClassroomRequest(
                classroom_id="c", task_space=pb.TaskSpace(low=[0, 0], high=[1, 1])
            ),
            timeout=30,
        )
        stub.AddStudent(
            pb.AddStudentRequest(
                classroom_id="c", student_id="s", teacher=pb.TeacherSpec(algorithm="random")
            ),
            timeout=30,
        )
        task = stub.SampleTask(pb.SampleTaskRequest(classroom_id="c", student_id="s"), timeout=30)
        raw = pb.ReportEpisodeRequest(
            classroom_id="c",
            student_id="s",
            result=pb.EpisodeResult(task_id=task.task_id, reward=1.0, task=[0.5] * 1_875_000),
        ).SerializeToString()
        assert len(raw) > 15_000_000
        call = channel.unary_unary("/classroom.v1.TeacherService/ReportEpisode")
        time.sleep(1.0)
        before = _rss_mb(server.process.pid)
        answers: list[tuple[grpc.StatusCode, str]] = []

        def send() -> None:
            try:
                call(raw, timeout=60)
                answers.append((C.OK, ""))
            except grpc.RpcError as error:
                answers.append((error.code(), error.details()))

        for _ in range(20):
            send()
        for _ in range(2):
            senders = [threading.Thread(target=send) for _ in range(8)]
            for sender in senders:
                sender.start()
            for sender in senders:
                sender.join(120)
        raw = pb.GetStudentRequest(classroom_id="c", student_id="s" * 15_000_000)
        raw = raw.SerializeToString()
        call = channel.unary_unary("/classroom.v1.TeacherService/GetStudent")
        for _ in range(10):
            send()
        time.sleep(2.0)  # the trim runs half a second after a large request
        after = _rss_mb(server.process.pid)
        channel.close()
    finally:
        exit_code, out = server.terminate()
    assert after - before < 100, f"RSS {before:.0f} MB -> {after:.0f} MB"
    assert len(answers) == 46
    reports, students = answers[:36], answers[36:]
    assert {code for code, _ in reports} <= {C.RESOURCE_EXHAUSTED, C.INVALID_ARGUMENT}
    for code, details in reports:
        if code == C.RESOURCE_EXHAUSTED:
            assert "ReportEpisode request holds at most 65,536 bytes" in details, details
        else:
            assert "a reported task has at most 64 values" in details, details
    assert {code for code, _ in students} == {C.RESOURCE_EXHAUSTED}
    assert "GetStudent request holds at most 65,536 bytes" in students[0][1]
    assert exit_code == 0, out


# -- issue 26 item 3: what is accepted can be sent back -----------------------------------


def _add_with_plan(stub: Any, sid: str, grid: int, room: str = "room") -> Any:
    return stub.AddStudent(
        pb.AddStudentRequest(
            classroom_id=room,
            student_id=sid,
            teacher=pb.TeacherSpec(algorithm="random", seed=1),
            assessments=pb.AssessmentPlan(pretest_grid=grid, pretrain_episodes=0),
        ),
        timeout=30,
    )


def test_a_pretest_that_could_not_be_sent_back_is_refused_at_the_door(stub: Any) -> None:
    """The issue's cases: 2-D grid 1000 (10^6 tasks) and 3-D grid 100 were accepted and
    could never be fetched; now AddStudent refuses them naming the limit and the largest
    grid it takes."""
    code, details = _refused(lambda r, timeout: _add_with_plan(stub, "big", 1000), None)
    assert code == C.INVALID_ARGUMENT
    assert "16,777,216 bytes" in details and "pretest_grid <= 724" in details, details
    stub.CreateClassroom(
        pb.CreateClassroomRequest(
            classroom_id="cube", task_space=pb.TaskSpace(low=[0, 0, 0], high=[1, 1, 1])
        ),
        timeout=10,
    )
    code, details = _refused(lambda r, timeout: _add_with_plan(stub, "big", 100, "cube"), None)
    assert code == C.INVALID_ARGUMENT and "pretest_grid <= 74" in details, details
    assert _add_with_plan(stub, "ok", 74, "cube").assessments.pretest_grid == 74


def test_the_largest_accepted_pretest_is_answered_with_both_assessments() -> None:
    limits = Limits(max_message_bytes=SMALL)
    with running_service(limits=limits) as (_, client):
        channel = grpc.insecure_channel(client.config.address)
        stub = pb_grpc.TeacherServiceStub(channel)
        stub.CreateClassroom(
            pb.CreateClassroomRequest(
                classroom_id="room", task_space=pb.TaskSpace(low=[0, 0], high=[1, 1])
            ),
            timeout=10,
        )
        code, details = _refused(lambda r, timeout: _add_with_plan(stub, "s", 46), None)
        assert code == C.INVALID_ARGUMENT and "65,536 bytes" in details
        assert "pretest_grid <= 45" in details, details
        _add_with_plan(stub, "s", 45)
        for kind in (pb.PRETEST, pb.FINAL):
            stub.ReportAssessment(
                pb.ReportAssessmentRequest(
                    classroom_id="room",
                    student_id="s",
                    assessment=pb.Assessment(kind=kind, episode=0, returns=[0.5] * 45**2),
                ),
                timeout=30,
            )
        plan = stub.GetAssessmentPlan(
            pb.GetAssessmentPlanRequest(classroom_id="room", student_id="s"), timeout=30
        )
        assert plan.task_count == 45**2 and len(plan.taken) == 2
        channel.close()


def _pool_db(db: str, grid: int, elders: int) -> None:
    """A stored 2-D classroom "room" whose pool holds ``elders`` toy elders that took
    their assessments on a pre-test grid of ``grid`` (under a 1 MiB message limit)."""
    with running_service(db=db, limits=Limits(max_message_bytes=1 << 20)) as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        for index in range(elders):
            name = f"e{index}"
            plan = AssessmentPlan(grid, PRETRAIN, join_pool=True, kind="k")
            client.add_student(
                "room", name, "alp-gmm", seed=index, hyperparameters=FAST, assessments=plan
            )
            learner = toy(0, seed=index)
            tasks = client.assessment_plan("room", name).tasks
            assert tasks is not None
            drive(client, "room", name, learner, PRETRAIN)
            client.report_assessment("room", name, "pretest", PRETRAIN, learner.profile(tasks))
            drive(client, "room", name, learner, ELDER_EPISODES - PRETRAIN)
            ack = client.report_assessment(
                "room", name, "final", ELDER_EPISODES, learner.profile(tasks)
            )
            assert ack.joined_pool, ack.pool_refusal


def test_a_pool_larger_than_a_message_is_answered_page_by_page(tmp_path: Path) -> None:
    """The issue's GetPool that failed for good (elders whose profiles together exceed
    the limit, also after a restart): each page holds what fits, at least one elder, and
    the clients read every page."""
    db = str(tmp_path / "pool.db")
    _pool_db(db, grid=60, elders=3)  # 57.6 kB of profiles each
    with running_service(db=db, limits=Limits(max_message_bytes=SMALL)) as (_, client):
        members = client.pool("room")
        assert [m.student_id for m in members] == ["e0", "e1", "e2"]
        assert len(members[2].elder["final"]) == 3600
        channel = grpc.insecure_channel(client.config.address)
        stub = pb_grpc.TeacherServiceStub(channel)
        starts, start = [], 0
        for _ in range(10):
            page = stub.GetPool(pb.GetPoolRequest(classroom_id="room", start=start), timeout=30)
            assert len(page.members) == 1 and page.ByteSize() <= SMALL
            starts.append(start)
            start = page.next_start
            if not start:
                break
        assert starts == [0, 1, 2]
        channel.close()
    with running_service(db=db) as (_, client):  # under the default limit: one page
        channel = grpc.insecure_channel(client.config.address)
        page = pb_grpc.TeacherServiceStub(channel).GetPool(
            pb.GetPoolRequest(classroom_id="room"), timeout=30
        )
        assert len(page.members) == 3 and page.next_start == 0
        channel.close()


def test_a_plan_stored_before_the_bound_stays_readable(tmp_path: Path) -> None:
    """A student whose plan outgrew the limit (stored under a larger one): it loads and
    is served; only GetAssessmentPlan is refused, saying why, instead of grpc's bare
    'Sent message larger than max'."""
    db = str(tmp_path / "legacy.db")
    with running_service(db=db, limits=Limits(max_message_bytes=1 << 20)) as (_, client):
        channel = grpc.insecure_channel(client.config.address)
        stub = pb_grpc.TeacherServiceStub(channel)
        stub.CreateClassroom(
            pb.CreateClassroomRequest(
                classroom_id="room", task_space=pb.TaskSpace(low=[0, 0], high=[1, 1])
            ),
            timeout=10,
        )
        _add_with_plan(stub, "s", 60)
        stub.ReportAssessment(
            pb.ReportAssessmentRequest(
                classroom_id="room",
                student_id="s",
                assessment=pb.Assessment(kind=pb.PRETEST, episode=0, returns=[0.5] * 3600),
            ),
            timeout=30,
        )
        channel.close()
    with running_service(db=db, limits=Limits(max_message_bytes=SMALL)) as (_, client):
        stored = client.get_student("room", "s").assessments
        assert stored is not None and stored.pretest_grid == 60
        assert client.sample_task("room", "s").task_id
        channel = grpc.insecure_channel(client.config.address)
        code, details = _refused(
            pb_grpc.TeacherServiceStub(channel).GetAssessmentPlan,
            pb.GetAssessmentPlanRequest(classroom_id="room", student_id="s"),
        )
        assert code == C.RESOURCE_EXHAUSTED
        assert "the answer to GetAssessmentPlan would be" in details
        assert "limit of 65,536 bytes" in details, details
        channel.close()


# -- issue 26 item 5: error messages never repeat unbounded input -------------------------


def _teacher(algorithm: str, **hyper: pb.HyperparameterValue) -> pb.TeacherSpec:
    return pb.TeacherSpec(algorithm=algorithm, seed=1, hyperparameters=hyper)


def test_errors_cut_what_they_echo_and_keep_their_code(stub: Any) -> None:
    """A 20,000-character algorithm or hyperparameter name, 2,000 pool kinds, a 10 MB
    algorithm name, a huge vector: each gets its own status code (not RESOURCE_EXHAUSTED
    'metadata size exceeds hard limit') and a message of a few hundred characters."""
    huge = "x" * 20_000
    number = pb.HyperparameterValue(number=0.1)
    vector = pb.HyperparameterValue(vector=pb.DoubleList(values=[0.5] * 100_000))
    cases = [
        (_teacher(huge), None, "unknown teacher"),
        (_teacher("x" * 10_000_000), None, "unknown teacher"),
        (_teacher("alp-gmm", **{huge: number}), None, "unknown hyperparameter"),
        (_teacher("alp-gmm", **{huge: pb.HyperparameterValue()}), None, "has no value"),
        (_teacher("oracle", easy_corner=vector), None, "easy_corner"),
        (
            _teacher("classroom-again"),
            pb.PriorSource(classroom=pb.FromClassroom(kinds=[f"k{i}" for i in range(2000)])),
            f"at most {MAX_KINDS} kinds",
        ),
        (
            _teacher("classroom-again"),
            pb.PriorSource(classroom=pb.FromClassroom(kinds=[huge])),
            "a kind is 0 to 64 characters",
        ),
    ]
    for teacher, prior, words in cases:
        request = pb.AddStudentRequest(
            classroom_id="room", student_id="s", teacher=teacher, prior=prior
        )
        code, details = _refused(stub.AddStudent, request)
        assert code == C.INVALID_ARGUMENT, (words, code, details[:200])
        assert words in details and len(details) < 400, details[:500]


def test_every_status_message_is_cut_to_what_a_trailer_holds() -> None:
    for text in ("é" * 100_000, "x" * 100_000, "%" * 10_000):
        code, details = status_for(ValueError(text))
        assert code == C.INVALID_ARGUMENT
        encoded = sum(1 if 0x20 <= b <= 0x7E and b != 0x25 else 3 for b in details.encode())
        assert encoded <= MAX_DETAILS_BYTES and "message cut" in details
    assert status_for(ValueError("short"))[1] == "short"
