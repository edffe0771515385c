"""A second run whose teacher keeps nothing of its prior is named as such: by ``classroom
run`` as it starts, in the results table and in the report (a real toy experiment on a
local Ray with the embedded teacher server, a few seconds), and the curriculum figure's
legend counts the episodes it really shows."""

from __future__ import annotations

import io
import re
import shutil
from pathlib import Path

import pytest

from orchestration import figures
from orchestration.experiment import ExperimentOutcome, RunOptions, run_experiment
from orchestration.progress import Progress
from orchestration.report import load_folder, write_report
from orchestration.spec import spec_from_dict
from student_worker.run_folder import RunFolder

pytest.importorskip("ray")

# LP is normalised to [0, 1] and the filter keeps LP > delta_LP: AGAIN-R's 1.0 keeps
# nothing, IN-R's 0.0 keeps every Gaussian with any progress (the non-empty control).
SPEC = spec_from_dict(
    {
        "name": "toy-empty-prior",
        "student": "toy",
        "conditions": ["alp-gmm", "again-r", "in-r"],
        "seeds": 1,
        "budget": 240,
        "eval_every": 60,
        "checkpoint_every": 60,
        "resources": {"num_cpus": 0.5},
        # Noisy returns: every Gaussian has some LP, so IN-R's filter keeps them.
        "toy": {"max_competence": 10, "mastery_threshold": 3, "reward_noise": 0.2},
        "teacher_hyperparameters": {
            # Fits every 20 episodes: the first fit has only 20 episodes behind it,
            # fewer than the figure's 50-episode window.
            "alp-gmm": {"fit_rate": 20},
            "again-r": {"delta_lp": 1.0},
            "in-r": {"delta_lp": 0.0},
        },
    }
)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, ExperimentOutcome, str]:
    out = tmp_path_factory.mktemp("toy-empty-prior")
    stream = io.StringIO()
    options = RunOptions(
        out=out, num_cpus=2, progress=Progress(stream, interactive=False), poll_s=0.2
    )
    outcome = run_experiment(SPEC, options)
    assert outcome.ok, outcome.failed
    return out, outcome, stream.getvalue()


def test_run_warns_once_naming_the_run_and_delta(finished):
    out, outcome, printed = finished
    assert [e.run_id for e in outcome.empty_priors] == ["again-r.s00"]
    warnings = [line for line in printed.splitlines() if line.startswith("WARNING")]
    assert len(warnings) == 1, printed
    assert "again-r.s00's prior is empty" in warnings[0]
    assert "LP > delta_LP = 1," in warnings[0]
    assert "low-exploration ALP-GMM alone" in warnings[0]
    # The first run's prior really is empty at 1.0 and not at IN-R's 0.0.
    prior = RunFolder(out / "runs" / "alp-gmm.s00").read_prior()
    assert len(prior.niches(1.0)) == 0 and len(prior.niches(0.0)) > 0


def test_results_table_marks_only_the_empty_condition(finished):
    out, outcome, _ = finished
    for text in (outcome.table, (out / "results.md").read_text()):
        assert re.search(r"^\| again-r \[1\] \| \d", text, re.MULTILINE), text
        assert re.search(r"^\| in-r \| \d", text, re.MULTILINE), text
        note = next(line for line in text.splitlines() if line.startswith("[1] "))
        assert note.startswith("[1] again-r: prior empty (seed 0 of 1): ")
        assert "LP > delta_LP = 1, so it ran as a low-exploration ALP-GMM alone" in note
        assert "[2]" not in text


def test_report_says_so_in_words(finished, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(finished[0], out)
    write_report([out])
    text = (out / "report.md").read_text()
    assert "**Empty priors.**" in text
    assert "`again-r.s00` (again-r, seed 0) ran with an empty expert curriculum" in text
    assert "`in-r.s00`" not in text


def test_report_of_a_folder_without_empty_priors_says_nothing(finished, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(finished[0], out)
    toml = (out / "experiment.toml").read_text()
    assert "delta_lp = 1.0" in toml
    (out / "experiment.toml").write_text(toml.replace("delta_lp = 1.0", "delta_lp = 0.0"))
    assert load_folder(out).empty_priors == []
    result = write_report([out])
    text = (out / "report.md").read_text()
    assert "Empty priors" not in text and not result.table.notes
    assert "[1]" not in text


def test_curriculum_legend_counts_the_episodes_shown(finished, monkeypatch, tmp_path):
    out = finished[0]
    drawn: list[list[figures.CurriculumPanel]] = []

    def capture(path: Path, panels: list[figures.CurriculumPanel], **_: object) -> Path:
        drawn.append(list(panels))
        return path

    monkeypatch.setattr(figures, "save_curricula", capture)
    figures.curriculum(load_folder(out), 0, tmp_path)
    labels = [p.tasks_label for p in drawn[0] if p.title.startswith("first run")]
    # The first fit, at episode 20, has 20 episodes behind it, not the window's 50.
    assert labels[0] == "tasks of the last 20 episodes"
    assert all(re.fullmatch(r"tasks of the last \d+ episodes", label) for label in labels)
    counts = [int(label.split()[4]) for label in labels]
    panels = [p for p in drawn[0] if p.title.startswith("first run")]
    assert counts == [len(p.recent_tasks) for p in panels]
    # The IN list panel is AGAIN-R's (the first second run): it says it is empty.
    assert drawn[0][-1].title.startswith("IN list C: empty (no Gaussian of 6 GMMs has LP > 1)")


def test_recent_tasks_label():
    assert figures.recent_tasks_label(30, 30) == "tasks of the last 30 episodes"
    assert figures.recent_tasks_label(1, 1) == "tasks of the last episode"
    assert figures.recent_tasks_label(5000, 2000) == "2000 of the tasks of the last 5000 episodes"
