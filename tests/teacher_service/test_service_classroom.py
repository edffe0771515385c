"""Classroom teaching in the service over a real loopback channel (issue 14): the pool,
assessments, the service's own choice of elder, and clear refusals that store nothing."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import grpc
import pytest

from teacher_service import convert
from teacher_service.api import teacher_pb2 as pb
from teacher_service.errors import AlreadyExistsError, FailedPreconditionError, NotFoundError
from teacher_service.models import AssessmentPlan
from teacher_service.testing import running_service
from tests.teacher_service.classroom_helpers import (
    CELLS,
    FAST,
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


@pytest.fixture(scope="module")
def pooled() -> Iterator[tuple[Any, list[str]]]:
    """A service whose classroom "room" holds four toy elders (kinds r0 and r2)."""
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        yield client, build_pool(client, "room")


def test_finished_students_join_the_pool_in_order(pooled: tuple[Any, list[str]]) -> None:
    client, names = pooled
    members = client.pool("room")
    assert [m.student_id for m in members] == names
    assert [m.position for m in members] == [0, 1, 2, 3]
    assert [m.kind for m in members] == ["r0", "r0", "r2", "r2"]
    for member in members:
        assert member.pretest_episode == PRETRAIN and member.episodes == 400
        assert member.prior_gmms > 0
        assert member.prior_gmms == len(client.export_prior("room", member.student_id).gmms)
        # The wire carries the prior's size only: no placeholder prior that reads like data.
        assert "prior" not in member.elder
        assert len(member.elder["pretest"]) == CELLS**2
        assert member.final_score > member.pretest_score >= 0
    assert client.get_student("room", names[0]).in_pool
    with pytest.raises(AlreadyExistsError, match="already in the pool"):
        client.add_to_pool("room", names[0])


def test_the_service_chooses_the_elder_at_the_pretest_as_the_library_does(
    pooled: tuple[Any, list[str]],
) -> None:
    client, names = pooled
    info = client.add_student(
        "room", "new-r2", "classroom-again", seed=5, hyperparameters=NEW_STUDENT, from_pool=()
    )
    assert info.prior_origin == "classroom"
    assert info.assessments is not None and info.assessments.pretest_grid == CELLS
    twin = local_twin(elders_of(client, "room", names), seed=5)
    learner, twin_learner = toy(2, seed=7), toy(2, seed=7)
    tasks = drive(client, "room", "new-r2", learner, PRETRAIN)
    follow(twin, twin_learner, tasks)
    before = client.curriculum("room", "new-r2").classroom_choice
    assert before is not None and before.pretest_due and before.elder == ""
    assert before.elders == tuple(names) and before.k == 2

    plan = client.assessment_plan("room", "new-r2")
    pretest = learner.profile(plan.tasks)
    ack = client.report_assessment("room", "new-r2", "pretest", PRETRAIN, pretest)
    outcome = twin.receive_pretest(twin_learner.profile(plan.tasks))
    assert not ack.duplicate and ack.choice is not None
    assert ack.choice.elder == outcome.selection.name
    assert ack.choice.elder.startswith("elder-r2"), "the nearest elders are of its own kind"
    assert [n.elder for n in ack.choice.neighbours] == [
        names[i] for i in outcome.selection.neighbours
    ]
    assert [n.distance for n in ack.choice.neighbours] == list(outcome.selection.distances)
    assert [n.score for n in ack.choice.neighbours] == list(outcome.selection.scores)
    state = client.curriculum("room", "new-r2")
    assert state.classroom_choice == ack.choice
    assert state.state.extra["phase"] == 1.0
    # After the switch, the service's tasks are still the library teacher's, one by one.
    tasks = drive(client, "room", "new-r2", learner, 60)
    follow(twin, twin_learner, tasks)
    # A retry of the pre-test is acknowledged with the same choice and applied once.
    again = client.report_assessment("room", "new-r2", "pretest", PRETRAIN, pretest)
    assert again.duplicate and again.choice is not None
    assert again.choice.elder == ack.choice.elder


def test_a_control_student_sees_only_the_kinds_it_is_given(
    pooled: tuple[Any, list[str]],
) -> None:
    client, _ = pooled
    client.add_student(
        "room",
        "control",
        "classroom-again",
        seed=6,
        hyperparameters=NEW_STUDENT,
        from_pool=("r0",),
    )
    choice = client.curriculum("room", "control").classroom_choice
    assert choice is not None and choice.elders == ("elder-r0-0", "elder-r0-1")
    assert client.get_student("room", "control").prior_origin == "classroom:r0"


def _status(call: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as raised:
        call()
    return raised.value.code(), raised.value.details()


def test_bad_assessments_are_refused_by_name_and_store_nothing(
    pooled: tuple[Any, list[str]],
) -> None:
    client, _ = pooled
    client.add_student(
        "room",
        "plain",
        "alp-gmm",
        seed=1,
        assessments=AssessmentPlan(CELLS, 20, join_pool=True, kind="r0"),
    )
    client.add_student("room", "no-plan", "random", seed=2)
    learner = toy(0)
    drive(client, "room", "plain", learner, 10)
    good = [0.0] * CELLS**2
    with pytest.raises(ValueError, match="has 3 returns, the pre-test set has 16 tasks"):
        client.report_assessment("room", "plain", "pretest", 10, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-finite"):
        client.report_assessment("room", "plain", "pretest", 10, [float("nan")] * 16)
    with pytest.raises(ValueError, match="has run 10 episodes"):
        client.report_assessment("room", "plain", "pretest", 11, good)
    with pytest.raises(FailedPreconditionError, match="after 20 pre-training episodes"):
        client.report_assessment("room", "plain", "pretest", 10, good)
    with pytest.raises(FailedPreconditionError, match="final assessment before its pre-test"):
        client.report_assessment("room", "plain", "final", 10, good)
    with pytest.raises(FailedPreconditionError, match="takes no assessments"):
        client.report_assessment("room", "no-plan", "pretest", 0, good)
    with pytest.raises(NotFoundError, match="no classroom 'nowhere'"):
        client.report_assessment("nowhere", "plain", "pretest", 10, good)
    # The raw proto: an assessment without its kind.
    stub_call = client._stub.ReportAssessment
    request = pb.ReportAssessmentRequest(
        classroom_id="room",
        student_id="plain",
        assessment=pb.Assessment(episode=10, returns=good),
    )
    code, details = _status(lambda: stub_call(request, timeout=10))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "PRETEST or FINAL" in details
    assert client.assessment_plan("room", "plain").taken == ()

    drive(client, "room", "plain", learner, 10)
    client.report_assessment("room", "plain", "pretest", 20, good)
    with pytest.raises(FailedPreconditionError, match="already took its pretest"):
        client.report_assessment("room", "plain", "pretest", 20, [1.0] * 16)
    with pytest.raises(FailedPreconditionError, match="precedes the pre-test at episode 20"):
        client.report_assessment("room", "plain", "final", 19, good)
    # A final assessment of a student whose ALP-GMM could not fit yet: recorded, not joined.
    ack = client.report_assessment("room", "plain", "final", 20, good)
    assert not ack.joined_pool and "fitted no GMM" in ack.pool_refusal
    assert [a.kind for a in client.assessment_plan("room", "plain").taken] == [
        "pretest",
        "final",
    ]
    assert client.get_student("room", "plain").episodes == 20


def test_bad_students_are_refused_by_name(pooled: tuple[Any, list[str]]) -> None:
    client, names = pooled
    with pytest.raises(ValueError, match="chooses its prior among the classroom's elders"):
        client.add_student(
            "room",
            "x1",
            "classroom-again",
            seed=1,
            hyperparameters=NEW_STUDENT,
            prior_from=names[0],
        )
    with pytest.raises(ValueError, match="only classroom teachers take the classroom's pool"):
        client.add_student("room", "x2", "alp-gmm", seed=1, from_pool=())
    with pytest.raises(FailedPreconditionError, match="no elder of the kinds \\['r9'\\]"):
        client.add_student(
            "room",
            "x3",
            "classroom-again",
            seed=1,
            hyperparameters=NEW_STUDENT,
            from_pool=("r9",),
        )
    with pytest.raises(FailedPreconditionError, match="pretrain_episodes = 50"):
        client.add_student(
            "room",
            "x4",
            "classroom-again",
            seed=1,
            hyperparameters={**NEW_STUDENT, "pretrain_episodes": 50},
            from_pool=(),
        )
    with pytest.raises(ValueError, match="join_pool: teacher 'random' fits no GMMs"):
        client.add_student(
            "room", "x5", "random", seed=1, assessments=AssessmentPlan(CELLS, 10, True)
        )
    with pytest.raises(ValueError, match="pretest_grid \\(3\\) differs"):
        client.add_student(
            "room",
            "x6",
            "classroom-again",
            seed=1,
            hyperparameters=NEW_STUDENT,
            from_pool=(),
            assessments=AssessmentPlan(3, PRETRAIN),
        )
    client.create_classroom("empty", LOW, HIGH, reward_range=REWARDS)
    with pytest.raises(FailedPreconditionError, match="pool of classroom 'empty' is empty"):
        client.add_student("empty", "x7", "classroom-again", seed=1, from_pool=())
    added = {s.student_id for s in client.get_classroom("room").students}
    assert not added & {"x1", "x2", "x3", "x4", "x5", "x6"}
    with pytest.raises(NotFoundError):
        client.pool("nowhere")


def test_a_plan_alone_is_refused_naming_the_hyperparameters_to_set(
    pooled: tuple[Any, list[str]],
) -> None:
    """A new user passes the elders' AssessmentPlan and no hyperparameters: the pre-test
    follows the hyperparameters (defaults 15 and 20000), so the refusal must name them,
    the student's values and the elders' ones."""
    client, _ = pooled
    elders = f"pretest_grid = {CELLS}, pretrain_episodes = {PRETRAIN} (4 elders)"
    with pytest.raises(FailedPreconditionError) as raised:
        client.add_student(
            "room",
            "y1",
            "classroom-again",
            seed=1,
            hyperparameters=FAST,
            assessments=AssessmentPlan(CELLS, PRETRAIN, kind="r2"),
        )
    message = str(raised.value)
    assert "its hyperparameters say pretest_grid = 15, pretrain_episodes = 20000" in message
    assert elders in message
    assert f"add it with the hyperparameters pretest_grid={CELLS}, pretrain_episodes=" in message
    # Only the grid differs: the refusal names it alone (it was a bare profile-length error).
    with pytest.raises(FailedPreconditionError) as raised:
        client.add_student(
            "room",
            "y2",
            "classroom-again",
            seed=1,
            hyperparameters={**NEW_STUDENT, "pretest_grid": CELLS + 1},
        )
    message = str(raised.value)
    assert f"pretest_grid = {CELLS + 1}, pretrain_episodes = {PRETRAIN}" in message
    assert elders in message
    assert message.endswith(f"add it with the hyperparameters pretest_grid={CELLS}")
    with pytest.raises(
        FailedPreconditionError, match=f"hyperparameters pretrain_episodes={PRETRAIN}$"
    ):
        client.add_student(
            "room",
            "y3",
            "classroom-again",
            seed=1,
            hyperparameters={**NEW_STUDENT, "pretrain_episodes": 50},
            from_pool=("r0",),
        )
    # With the elders' values as hyperparameters, the same plan is accepted.
    info = client.add_student(
        "room",
        "y4",
        "classroom-again",
        seed=1,
        hyperparameters=NEW_STUDENT,
        assessments=AssessmentPlan(CELLS, PRETRAIN, kind="r2"),
    )
    assert info.assessments is not None and info.assessments.kind == "r2"
    added = {s.student_id for s in client.get_classroom("room").students}
    assert not added & {"y1", "y2", "y3"}


def test_no_prior_source_is_the_whole_pool_like_an_empty_one(
    pooled: tuple[Any, list[str]],
) -> None:
    """from_pool=None (the default) and from_pool=() both mean every elder, and so does an
    AddStudentRequest without PriorSource (what another language's client sends)."""
    client, names = pooled
    client.add_student("room", "all-none", "classroom-again", seed=2, hyperparameters=NEW_STUDENT)
    client.add_student(
        "room", "all-empty", "classroom-again", seed=2, hyperparameters=NEW_STUDENT, from_pool=()
    )
    raw = pb.AddStudentRequest(
        classroom_id="room",
        student_id="all-raw",
        teacher=pb.TeacherSpec(
            algorithm="classroom-again",
            seed=2,
            hyperparameters=convert.hyperparameters_to_proto(NEW_STUDENT),
        ),
    )
    assert not raw.HasField("prior")
    client._stub.AddStudent(raw, timeout=10)
    for sid in ("all-none", "all-empty", "all-raw"):
        assert client.get_student("room", sid).prior_origin == "classroom"
        choice = client.curriculum("room", sid).classroom_choice
        assert choice is not None and choice.elders == tuple(names), sid


def test_a_student_can_be_marked_into_the_pool() -> None:
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        plan = AssessmentPlan(CELLS, PRETRAIN, join_pool=False, kind="r0")
        client.add_student(
            "room", "marked", "alp-gmm", seed=4, hyperparameters=FAST, assessments=plan
        )
        with pytest.raises(FailedPreconditionError, match="before its pretest and final"):
            client.add_to_pool("room", "marked")
        learner = toy(0, seed=4)
        tasks = client.assessment_plan("room", "marked").tasks
        drive(client, "room", "marked", learner, PRETRAIN)
        client.report_assessment("room", "marked", "pretest", PRETRAIN, learner.profile(tasks))
        drive(client, "room", "marked", learner, 200)
        ack = client.report_assessment("room", "marked", "final", 300, learner.profile(tasks))
        assert not ack.joined_pool and ack.pool_refusal == ""
        assert client.pool("room") == []
        member = client.add_to_pool("room", "marked")
        assert member.student_id == "marked" and member.position == 0 and member.kind == "r0"
        assert [m.student_id for m in client.pool("room")] == ["marked"]
        # Deleting the classroom deletes its pool.
        client.delete_classroom("room")
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        assert client.pool("room") == []


def test_train_elder_helper_reports_the_join() -> None:
    """The helper the kill -9 test relies on: one elder, one join, one pool row."""
    with running_service() as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        ack = train_elder(client, "room", "e", 0, seed=1)
        assert ack.joined_pool and not ack.duplicate
        assert [m.student_id for m in client.pool("room")] == ["e"]


def stored_pool_of_elders(db: str, kinds: dict[str, int]) -> None:
    """A service file whose classroom "room" holds toy elders of ``kinds`` (name: kind)."""
    with running_service(db=db) as (_, client):
        client.create_classroom("room", LOW, HIGH, reward_range=REWARDS)
        for name, kind in kinds.items():
            assert train_elder(client, "room", name, kind, seed=3).joined_pool


def test_an_unreadable_pool_row_is_left_out_and_later_elders_still_join(tmp_path) -> None:
    import sqlite3

    db = str(tmp_path / "pool.db")
    stored_pool_of_elders(db, {"a": 0, "b": 2})
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE pool SET elder = '{not json' WHERE student_id = 'a'")
    with running_service(db=db) as (_, client):
        assert [(m.student_id, m.position) for m in client.pool("room")] == [("b", 1)]
        assert client.get_student("room", "a").in_pool  # its row is kept, for repair
        with pytest.raises(AlreadyExistsError):
            client.add_to_pool("room", "a")
        assert train_elder(client, "room", "c", 0, seed=4).joined_pool
        assert [(m.student_id, m.position) for m in client.pool("room")] == [("b", 1), ("c", 2)]


def test_an_elder_with_a_damaged_prior_is_left_out_before_a_student_freezes_the_pool(
    tmp_path,
) -> None:
    """Its profiles still read, but not its curriculum: the elder is left out when the
    pool is read back (not found broken later, by the AddStudent that would freeze it)."""
    import json
    import sqlite3

    db = str(tmp_path / "pool.db")
    stored_pool_of_elders(db, {"a": 0, "b": 0})
    with sqlite3.connect(db) as conn:
        (stored,) = conn.execute("SELECT elder FROM pool WHERE student_id = 'a'").fetchone()
        elder = json.loads(stored)
        elder["prior"] = {"gmms": "not a list"}
        conn.execute("UPDATE pool SET elder = ? WHERE student_id = 'a'", (json.dumps(elder),))
    with running_service(db=db) as (_, client):
        assert [m.student_id for m in client.pool("room")] == ["b"]
        client.add_student(
            "room", "new", "classroom-again", seed=5, hyperparameters=NEW_STUDENT, from_pool=()
        )
        choice = client.curriculum("room", "new").classroom_choice
        assert choice is not None and choice.elders == ("b",)
