"""The student worker without Ray: a real teacher server on a loopback port, real files.

The worker's promise: whatever crashes, every acknowledged episode is counted once by the
teacher and trained on once by the learner, and the toy student ends exactly where an
uninterrupted run ends.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from student_worker.learners import LearnerSpec, ToyLearner
from student_worker.toy import ToyStudentConfig
from student_worker.worker import (
    CHECKPOINT,
    HALF,
    JOURNAL,
    PRIOR,
    StudentWorker,
    WorkerConfig,
    read_journal,
    read_metrics,
)
from teacher_service.testing import running_service

TOY = ToyStudentConfig(max_competence=10, mastery_threshold=7, grid_transform="flip")
LOW, HIGH = (0.0, 0.0), (3.0, 6.0)


@pytest.fixture()
def service():
    with running_service() as (server, client):
        client.create_classroom("toy", LOW, HIGH, reward_range=(0.0, 1.0))
        yield server, client


def _config(tmp: Path, port: int, student: str, budget: int, **kw) -> WorkerConfig:
    return WorkerConfig(
        run_dir=str(tmp / student),
        teacher_address=f"127.0.0.1:{port}",
        classroom_id="toy",
        student_id=student,
        learner=LearnerSpec("toy", seed=7, toy=TOY),
        budget=budget,
        eval_every=kw.pop("eval_every", 100),
        checkpoint_every=kw.pop("checkpoint_every", 50),
        **kw,
    )


def _competence(run_dir: Path) -> np.ndarray:
    learner = ToyLearner(LearnerSpec("toy", seed=7, toy=TOY))
    learner.load(run_dir / CHECKPOINT)
    return learner.student.competence


@pytest.fixture()
def port(service):
    _, client = service
    return int(client.address.rsplit(":", 1)[1])


def test_a_run_reports_every_episode_once_and_scores_on_schedule(service, port, tmp_path):
    _, client = service
    client.add_student("toy", "a", "alp-gmm", seed=3)
    worker = StudentWorker(num_threads=1, uses_torch=False)
    result = worker.run(_config(tmp_path, port, "a", budget=600), 600)
    assert (result.episodes, result.used, result.replayed) == (600, 600, 0)
    info = client.get_student("toy", "a")
    assert info.episodes == 600
    assert info.tasks_issued == 601  # the next task is pending, for a later stage
    journal = read_journal(tmp_path / "a")
    assert [row["n"] for row in journal] == list(range(1, 601))
    assert len({row["task_id"] for row in journal}) == 600
    assert [row["used"] for row in read_metrics(tmp_path / "a")] == list(range(0, 601, 100))
    # Every row is the JSON of {n, task_id, task, reward, steps}, one per line.
    lines = (tmp_path / "a" / JOURNAL).read_text().splitlines()
    assert lines == [json.dumps(row) for row in journal]
    assert list(journal[0]) == ["n", "task_id", "task", "reward", "steps"]


@pytest.mark.parametrize(
    "row",
    [
        (1, "t3.17", [0.1, 5.999999999999999], 0.7, 1),
        (12, "t1.0", [-0.0, 1e-300, 3.0], 1.0, 1),
        (7, "t2.5", [1.5, 2.5], float("nan"), 1),  # JSON's NaN, as json.dumps writes it
        (7, "t2.5", [1.5, float("inf")], -0.0, 1),
        (2, "t2.5", [np.float64(1.25), 2.0], np.float64(-17.5), 1600),  # SAC's types
        (3, 'odd "id" é', [0.5], 0.25, 2),
    ],
)
def test_journal_rows_are_the_json_of_the_row(row):
    from student_worker.worker import _journal_line

    n, task_id, task, reward, steps = row
    expected = {"n": n, "task_id": task_id, "task": task, "reward": reward, "steps": steps}
    assert _journal_line(*row) == (json.dumps(expected) + "\n").encode()


def test_resume_replays_the_journal_and_matches_an_uninterrupted_run(service, port, tmp_path):
    _, client = service
    client.add_student("toy", "straight", "alp-gmm", seed=3)
    client.add_student("toy", "crashed", "alp-gmm", seed=3)
    StudentWorker(1, False).run(_config(tmp_path, port, "straight", 500), 500)

    crashed = tmp_path / "crashed"
    StudentWorker(1, False).run(_config(tmp_path, port, "crashed", 500), 200)
    kept = tmp_path / "kept"
    shutil.copytree(crashed / CHECKPOINT, kept)  # the checkpoint at 200 episodes
    StudentWorker(1, False).run(_config(tmp_path, port, "crashed", 500), 337)
    # A crash after episode 337 was journalled and acknowledged, before any checkpoint:
    shutil.rmtree(crashed / CHECKPOINT)
    shutil.copytree(kept, crashed / CHECKPOINT)
    with (crashed / JOURNAL).open("a") as journal:
        journal.write('{"n": 338, "task_id": "t')  # torn by the crash mid-write

    result = StudentWorker(1, False).run(_config(tmp_path, port, "crashed", 500), 500)
    assert result.replayed == 137
    assert result.episodes == 500
    assert client.get_student("toy", "crashed").episodes == 500
    assert client.get_student("toy", "crashed").tasks_issued == 501
    np.testing.assert_array_equal(_competence(crashed), _competence(tmp_path / "straight"))
    assert [r["task"] for r in read_journal(crashed)] == [
        r["task"] for r in read_journal(tmp_path / "straight")
    ]
    scores = [(r["used"], r["score"]) for r in read_metrics(crashed)]
    assert scores == [(r["used"], r["score"]) for r in read_metrics(tmp_path / "straight")]


def test_first_run_milestone_keeps_the_half_learner_and_the_prior(service, port, tmp_path):
    _, client = service
    client.add_student("toy", "first", "alp-gmm", seed=3, hyperparameters={"fit_rate": 100})
    config = _config(tmp_path, port, "first", 600, milestone_at=300)
    StudentWorker(1, False).run(config, 300)
    prior = json.loads((tmp_path / "first" / PRIOR).read_text())
    assert prior["episodes"] == 300 and len(prior["gmms"]) == 3  # fits at 100, 200, 300
    half = _competence(tmp_path / "first")
    # Continue to the end; the half checkpoint stays what it was at 300 episodes.
    StudentWorker(1, False).run(config, 600)
    learner = ToyLearner(LearnerSpec("toy", seed=7, toy=TOY))
    learner.load(tmp_path / "first" / HALF)
    np.testing.assert_array_equal(learner.student.competence, half)
    assert client.get_student("toy", "first").episodes == 600

    # A fine-tuned second run starts from that grid, with the prior uploaded.
    client.add_student("toy", "second", "again-r", seed=4, prior=prior)
    second = _config(tmp_path, port, "second", 300, init_from=str(tmp_path / "first" / HALF))
    StudentWorker(1, False).run(second, 300)
    assert read_metrics(tmp_path / "second")[0]["score"] == pytest.approx(
        100.0 * float((half > TOY.mastery_threshold).mean())
    )


def test_evaluations_are_also_tensorboard_scalars(service, port, tmp_path):
    from student_worker.tensorboard import read_scalars

    _, client = service
    client.add_student("toy", "tb", "random", seed=3)
    StudentWorker(1, False).run(_config(tmp_path, port, "tb", budget=300), 300)
    (event_file,) = (tmp_path / "tb" / "tb").glob("events.out.tfevents.*")
    scores = [(step, value) for tag, step, value in read_scalars(event_file) if tag == "eval/score"]
    metrics = read_metrics(tmp_path / "tb")
    assert scores == [(r["used"], pytest.approx(r["score"])) for r in metrics]
    assert [s for s, _ in scores] == [0, 100, 200, 300]


def test_reading_a_live_journal_never_changes_it(tmp_path):
    """Regression: readers used to cut a "torn" last line, which on a live run is a row
    the worker is still writing; the worker then appended after the cut, and the journal
    lost a row in the middle (seen once in the SIGINT-resume test)."""
    run_dir = tmp_path / "live"
    run_dir.mkdir()
    path = run_dir / JOURNAL
    row = json.dumps({"n": 1, "task_id": "t1.0", "task": [0.5, 0.5], "reward": 0.0, "steps": 1})
    with path.open("ab") as journal:
        journal.write((row + "\n").encode())
        journal.write(row[:20].encode())  # half of the next row is out, the rest follows
        journal.flush()
        assert [r["n"] for r in read_journal(run_dir)] == [1]
        assert read_metrics(run_dir) == []
        journal.write((row[20:] + "\n").encode())
    assert path.read_text() == row + "\n" + row + "\n"  # both rows, intact


def test_a_toy_paper_first_run_has_twenty_gmms_to_distil(service, port, tmp_path):
    """toy-paper's first run (K/2 episodes of ALP-GMM at rho = 10%, its grid) exports a
    prior of 20 GMMs, as the paper's first runs hold, and IN keeps most of them."""
    from orchestration.cli_run import load_preset
    from teacher_service.teachers.prior import Prior

    spec = load_preset("toy-paper")
    assert spec.half >= 5000
    _, client = service
    client.add_student("toy", "first", "alp-gmm", seed=3, hyperparameters={"rho": 0.1})
    config = WorkerConfig(
        run_dir=str(tmp_path / "first"),
        teacher_address=f"127.0.0.1:{port}",
        classroom_id="toy",
        student_id="first",
        learner=LearnerSpec("toy", seed=7, toy=spec.toy),
        budget=spec.budget,
        eval_every=spec.eval_every,
        checkpoint_every=spec.checkpoint_every,
        milestone_at=spec.half,
    )
    result = StudentWorker(1, False).run(config, spec.half)
    assert result.episodes == spec.half
    prior = Prior.from_dict(json.loads((tmp_path / "first" / PRIOR).read_text()))
    assert len(prior.gmms) == 20
    assert len(prior.niches(0.1)) >= 10
