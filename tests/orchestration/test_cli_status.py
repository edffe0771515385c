"""``classroom status`` against a real server: text, JSON and the curriculum plot."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from orchestration.cli import build_parser, main
from teacher_service.models import AssessmentPlan
from teacher_service.testing import running_service


@pytest.fixture(scope="module")
def address() -> Iterator[str]:
    with running_service() as (_, client):
        client.create_classroom("walker", [0, 0], [3, 6], names=["height", "spacing"])
        client.add_student(
            "walker", "s0", "alp-gmm", seed=1, hyperparameters={"fit_rate": 30, "max_components": 4}
        )
        client.add_student("walker", "r", "random", seed=2)
        for student in ("s0", "r"):
            with client.episodes("walker", student) as stream:
                task = stream.first()
                for _ in range(70):
                    reward = float(300 * np.exp(-((task.values[0] - 1) ** 2)))
                    task = stream.report(task.task_id, reward)
        yield client.address


def test_lists_classrooms_and_students(address: str, capsys: pytest.CaptureFixture) -> None:
    assert main(["status", "--address", address]) == 0
    out = capsys.readouterr().out
    assert "classroom walker: height in [0, 3], spacing in [0, 6]" in out
    assert "s0" in out and "alp-gmm" in out and "70" in out


def test_student_curriculum_as_json(address: str, capsys: pytest.CaptureFixture) -> None:
    assert main(["status", "--address", address, "walker", "s0", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    curriculum = report["curriculum"]
    assert curriculum["episodes"] == 70 and curriculum["fit_count"] == 2
    assert curriculum["gaussians"] and all("alp" in g for g in curriculum["gaussians"])
    assert report["students"][0]["student"] == "s0"


def test_plot_draws_the_gaussians(
    address: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    path = tmp_path / "curriculum.png"
    assert main(["status", "--address", address, "walker", "--plot", str(path)]) == 0
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    assert "plot written" in capsys.readouterr().out
    single = tmp_path / "s0.png"
    assert main(["status", "--address", address, "walker", "s0", "--plot", str(single)]) == 0
    assert single.exists()


def test_usage_errors(address: str, capsys: pytest.CaptureFixture) -> None:
    assert main(["status", "--address", address, "--plot", "x.png"]) == 2
    assert "--plot needs a CLASSROOM" in capsys.readouterr().err
    assert main(["status", "--address", address, "nope"]) == 1
    assert "NOT_FOUND: no classroom 'nope'" in capsys.readouterr().err


def test_serve_binds_loopback_by_default() -> None:
    args = build_parser().parse_args(["serve"])
    assert args.address.startswith("127.0.0.1:") and args.sync == "normal"


def test_shows_the_pool_and_each_classroom_students_choice(
    capsys: pytest.CaptureFixture,
) -> None:
    from tests.teacher_service.classroom_helpers import (
        HIGH,
        LOW,
        NEW_STUDENT,
        PRETRAIN,
        REWARDS,
        build_pool,
        drive,
        toy,
    )

    with running_service() as (_, client):
        client.create_classroom("toys", LOW, HIGH, reward_range=REWARDS)
        names = build_pool(client, "toys")
        for sid in ("waiting", "chosen"):
            client.add_student(
                "toys", sid, "classroom-again", seed=3, hyperparameters=NEW_STUDENT, from_pool=()
            )
        # Two elders of kind r2 in a pool of four: k = 3 lets an r0 elder win, k = 2 not.
        for sid, k in (("few-r2", 3), ("enough-r2", 2)):
            client.add_student(
                "toys",
                sid,
                "classroom-again",
                seed=3,
                hyperparameters={**NEW_STUDENT, "k": k},
                from_pool=(),
                assessments=AssessmentPlan(0, 0, kind="r2"),
            )
        learner = toy(2)
        drive(client, "toys", "chosen", learner, PRETRAIN)
        tasks = client.assessment_plan("toys", "chosen").tasks
        ack = client.report_assessment(
            "toys", "chosen", "pretest", PRETRAIN, learner.profile(tasks)
        )
        assert ack.choice is not None
        assert main(["status", "--address", client.address, "toys", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert [m["student"] for m in report["pool"]] == names
        assert [m["kind"] for m in report["pool"]] == ["r0", "r0", "r2", "r2"]
        assert report["choices"]["chosen"]["elder"] == ack.choice.elder
        assert [n["elder"] for n in report["choices"]["chosen"]["neighbours"]] == [
            n.elder for n in ack.choice.neighbours
        ]
        assert report["choices"]["waiting"]["elder"] == ""
        warning = (
            "k = 3 but only 2 of its 4 elders are of kind r2: elders of other kinds can be chosen"
        )
        assert report["choices"]["few-r2"]["kind"] == "r2"
        assert report["choices"]["few-r2"]["kind_warning"] == warning
        assert report["choices"]["enough-r2"]["kind_warning"] == ""
        assert report["choices"]["waiting"]["kind_warning"] == ""  # no kind to compare with
        assert main(["status", "--address", client.address, "toys"]) == 0
        out = capsys.readouterr().out
        assert "pool: 4 elders" in out and "elder-r2-1" in out
        assert f"chosen: chose {ack.choice.elder} at episode {PRETRAIN}" in out
        assert "waiting: no elder chosen yet (among 4 elders, k = 2)" in out
        assert out.count("warning: ") == 1
        assert (
            f"few-r2: no elder chosen yet (among 4 elders, k = 3); pre-test after {PRETRAIN}" in out
        )
        assert f"    warning: {warning}\n" in out
