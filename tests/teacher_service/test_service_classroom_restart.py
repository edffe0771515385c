"""``classroom serve`` killed with -9 around classroom teaching: the pool, the assessments
and the choice of elder come back exactly, and the students carry on as if never killed."""

from __future__ import annotations

from pathlib import Path

from teacher_service.client import TeacherClient
from tests.teacher_service.classroom_helpers import (
    HIGH,
    LOW,
    NEW_STUDENT,
    PRETRAIN,
    REWARDS,
    build_pool,
    drive,
    elders_of,
    follow,
    local_twin,
    toy,
    train_elder,
)
from tests.teacher_service.test_service_restart import Serve


def _client(address: str) -> TeacherClient:
    client = TeacherClient(address, timeout=30, retries=40, backoff_s=0.1)
    client.wait_ready(30)
    return client


def test_kill_9_keeps_the_pool_and_the_choice_and_resumes_exactly(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    server = Serve(db)
    address = server.address
    client = _client(address)
    client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
    names = build_pool(client, "room")
    elders = elders_of(client, "room", names)
    pool_before = [(m.student_id, m.kind, m.elder, m.final_score) for m in client.pool("room")]

    # A new student up to its pre-test, the choice, and some episodes after it.
    client.add_student(
        "room", "new", "classroom-again", seed=9, hyperparameters=NEW_STUDENT, from_pool=()
    )
    learner, twin_learner = toy(2, seed=8), toy(2, seed=8)
    twin = local_twin(elders, seed=9)
    follow(twin, twin_learner, drive(client, "room", "new", learner, PRETRAIN))
    tasks = client.assessment_plan("room", "new").tasks
    pretest = learner.profile(tasks)
    ack = client.report_assessment("room", "new", "pretest", PRETRAIN, pretest)
    twin.receive_pretest(twin_learner.profile(tasks))
    follow(twin, twin_learner, drive(client, "room", "new", learner, 25))
    state_before = client.curriculum("room", "new")
    # A fifth elder whose final assessment is the very last thing before the kill.
    joined = train_elder(client, "room", "late", 0, seed=77)
    assert joined.joined_pool
    client.close()

    server.kill9()
    server = Serve(db, address)
    client = _client(address)
    try:
        members = client.pool("room")
        assert [(m.student_id, m.kind, m.elder, m.final_score) for m in members[:4]] == pool_before
        assert [m.student_id for m in members] == [*names, "late"]
        assert client.get_student("room", "late").in_pool
        state = client.curriculum("room", "new")
        assert state.classroom_choice == ack.choice == state_before.classroom_choice
        assert state.version == state_before.version
        assert state.state == state_before.state
        # The pre-test is recorded once: a retry after the restart is a duplicate.
        retry = client.report_assessment("room", "new", "pretest", PRETRAIN, pretest)
        assert retry.duplicate and retry.choice == ack.choice
        # The student carries on exactly where it was (its teacher, its RNG, its expert).
        follow(twin, twin_learner, drive(client, "room", "new", learner, 40))
        # A new student added after the restart chooses among the five, as the library does.
        client.add_student(
            "room",
            "after",
            "classroom-again",
            seed=10,
            hyperparameters=NEW_STUDENT,
            from_pool=("r0",),
        )
        choice = client.curriculum("room", "after").classroom_choice
        assert choice is not None
        assert choice.elders == ("elder-r0-0", "elder-r0-1", "late")
    finally:
        client.close()
        code, _ = server.terminate()
    assert code == 0
