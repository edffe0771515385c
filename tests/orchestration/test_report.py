"""``classroom report`` on a small, real, finished toy experiment (Ray + teacher server),
and on a partial copy of it."""

from __future__ import annotations

import csv
import dataclasses
import io
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from orchestration.cli import main
from orchestration.experiment import RunOptions, run_experiment
from orchestration.progress import Progress
from orchestration.report import build_table, format_report_table, load_folder, write_report
from orchestration.spec import spec_from_dict

CONDITIONS = ["alp-gmm", "again-r", "in-r fine-tune", "oracle", "random"]
SPEC = spec_from_dict(
    {
        "name": "toy-report",
        "student": "toy",
        "conditions": CONDITIONS,
        "seeds": 2,
        "budget": 240,
        "eval_every": 60,
        "checkpoint_every": 60,
        "resources": {"num_cpus": 0.5},
        "toy": {"max_competence": 10, "mastery_threshold": 3, "grid_transform": "flip"},
    }
)
FIGURES = ["curves.png", "final_box.png", "curriculum_s00.png", "second_runs_s00.png"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """The experiment, run once for the module; ``classroom run``'s end writes no report
    here (run_experiment is the library call), so every test writes its own."""
    out = tmp_path_factory.mktemp("toy-report")
    progress = Progress(io.StringIO(), interactive=False)
    outcome = run_experiment(SPEC, RunOptions(out=out, num_cpus=2, progress=progress, poll_s=0.2))
    assert outcome.ok, outcome.failed
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("figures", "report.md"))
    return dst


def test_report_has_every_condition_and_every_figure(finished, tmp_path):
    out = _copy(finished, tmp_path / "run")
    assert main(["report", str(out)]) == 0
    text = (out / "report.md").read_text()
    for label in CONDITIONS:
        # A second run whose prior came out empty carries a footnote mark ("again-r [1]").
        assert re.search(rf"^\| {re.escape(label)}( \[\d\])? \| \d", text, re.MULTILINE), label
    for name in FIGURES:
        path = out / "figures" / name
        assert path.stat().st_size > 5000, name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"](figures/{name})" in text  # relative link
    assert "all 10 runs finished" in text
    assert "Curriculum of seed 0" in text


def test_table_cells_are_the_runs_statistics(finished):
    report = load_folder(finished)
    table = build_table([report])
    reference = report.values("alp-gmm")
    assert reference.size == 2
    for label, row in zip(table.rows, table.cells, strict=True):
        values = report.values(label)
        assert row[0].n == 2
        assert row[0].mean == pytest.approx(values.mean())
        assert row[0].std == pytest.approx(np.std(values))
        if label != "alp-gmm" and not np.array_equal(values, reference):
            p = stats.ttest_ind(values, reference, equal_var=False).pvalue
            assert np.isnan(row[0].p) == np.isnan(p)
    # Second runs have no K/2 cell; baselines do.
    half = dict(zip(table.rows, (r[1] for r in table.cells), strict=True))
    assert half["again-r"].n == 0 and half["random"].n == 2


def test_csv_and_latex_parse(finished, tmp_path, capsys):
    out = _copy(finished, tmp_path / "run")
    assert main(["report", str(out), "--format", "csv", "--plots", str(tmp_path / "p")]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert {r["condition"] for r in rows} == set(CONDITIONS)
    assert len(rows) == 2 * len(CONDITIONS)  # at K and at K/2
    at_k = [r for r in rows if "at K =" in r["column"]]
    assert all(int(r["n"]) == 2 and float(r["mean"]) >= 0 for r in at_k)
    assert (tmp_path / "p" / "curves.png").exists()
    assert main(["report", str(out), "--format", "latex", "--seed", "1"]) == 0
    latex = capsys.readouterr().out
    assert latex.startswith("\\begin{tabular}") and latex.rstrip().endswith("\\end{tabular}")
    for label in CONDITIONS:
        line = next(x for x in latex.splitlines() if x.startswith(f"{label} &"))
        assert line.endswith("\\\\") and "\\pm" in line
    assert (out / "figures" / "curriculum_s01.png").exists()


def test_two_folders_give_one_column_each(finished, tmp_path):
    a = _copy(finished, tmp_path / "a")
    b = _copy(finished, tmp_path / "b")
    toml = (b / "experiment.toml").read_text().replace('"toy-report"', '"toy-report-b"')
    (b / "experiment.toml").write_text(toml)
    result = write_report([a, b], fmt="md")
    assert len(result.table.columns) == 2
    assert all("toy-report" in c for c in result.table.columns)
    assert (a / "figures" / "toy-report-b_curves.png").exists()


def test_partial_experiment_names_what_is_missing(finished, tmp_path):
    out = _copy(finished, tmp_path / "partial")
    shutil.rmtree(out / "runs" / "random.s00")  # never started
    shutil.rmtree(out / "runs" / "again-r.s00" / "checkpoint")  # stopped part-way
    (out / "runs" / "again-r.s00" / "progress.json").write_text('{"used": 60}')
    result = write_report([out])
    text = (out / "report.md").read_text()
    assert "**partial** — 2 of 10 runs have not finished" in text
    assert "  - again-r: seed 0 stopped at 60/120 episodes\n" in text
    assert "  - random: seeds 0 not started\n" in text
    rows = dict(zip(result.table.rows, result.table.cells, strict=True))
    assert rows["random"][0].n == 1 and rows["again-r"][0].n == 1
    assert result.missing["toy-report"]["random"] == {0: 0}
    # Seed 0 is incomplete, so the curriculum drawn by default is seed 1's.
    assert result.seed == 1


def test_nothing_run_yet_lists_seed_ranges(finished, tmp_path):
    out = tmp_path / "fresh"
    out.mkdir()
    shutil.copy(finished / "experiment.toml", out)
    result = write_report([out])
    text = (out / "report.md").read_text()
    assert "**partial** — 10 of 10 runs have not finished" in text
    assert "  - oracle: seeds 0-1 not started\n" in text
    assert result.seed is None and "no curriculum to draw" in text
    assert (out / "figures" / "curves.png").exists()


def test_not_an_experiment_folder(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "no experiment.toml" in capsys.readouterr().err


def test_the_end_of_classroom_run_writes_the_report_and_never_fails(finished, tmp_path, capsys):
    from orchestration.cli_report import report_after_run

    out = _copy(finished, tmp_path / "run")
    report_after_run(out)
    assert (out / "report.md").exists() and (out / "figures" / "curves.png").exists()
    report_after_run(tmp_path / "nothing-here")  # warns only: the results are on disk
    assert "report not written" in capsys.readouterr().err


def test_results_md_is_the_reports_table_1(finished):
    """One Table 1: what ``classroom run`` writes to results.md is the report's table."""
    expected = format_report_table(build_table([load_folder(finished)]))
    assert (finished / "results.md").read_text() == f"# toy-report\n\n{expected}\n"


def test_walker_folders_add_their_mean_test_return(finished, tmp_path):
    """Walkers show progress in returns long before they master tasks: Table 1 has a
    return column for them (the folder is the toy's, relabelled; its rows carry returns)."""
    report = load_folder(finished)
    spec = dataclasses.replace(report.spec, student="walker-short")
    summary = {
        label: {
            seed: {
                **scores,
                "start_return": -5.0 * int(seed),
                "final_return": 10.0 * int(seed) + 1.0,
            }
            for seed, scores in rows.items()
        }
        for label, rows in report.summary.items()
    }
    walker = dataclasses.replace(report, spec=spec, summary=summary)
    table = build_table([walker])
    assert table.columns[-2:] == (
        "mean test return at the start",
        f"mean test return at K = {spec.budget}",
    )
    for row in table.cells:
        assert (row[-2].mean, row[-2].n) == (-2.5, 2)  # seeds 0 and 1: returns 0 and -5
        assert (row[-1].mean, row[-1].n) == (6.0, 2)  # seeds 0 and 1: returns 1 and 11
    assert "mean test return" not in "".join(build_table([report]).columns)


def test_run_scores_read_a_walkers_start_and_end_from_its_metrics(tmp_path):
    import json

    from orchestration.results import run_scores
    from student_worker.run_folder import RunFolder

    folder = RunFolder(tmp_path / "run")
    folder.path.mkdir()
    rows = [
        {"episodes": 0, "used": 0, "time": 0.0, "score": 8.0, "mean_return": -22.0},
        {"episodes": 40, "used": 10_000, "time": 1.0, "score": 16.0, "mean_return": 20.0},
        {"episodes": 90, "used": 20_000, "time": 2.0, "score": 24.0, "mean_return": 42.0},
    ]
    folder.metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    scores = run_scores(folder, half=10_000)
    assert scores == {
        "half": 16.0,
        "final": 24.0,
        "used": 20_000,
        "start_return": -22.0,
        "final_return": 42.0,
    }


def test_the_legend_speaks_of_second_runs_only_when_the_table_has_them():
    import numpy as np

    from orchestration.statistics import cell
    from orchestration.table import SECOND_RUNS_LEGEND, Table

    one = (cell(np.array([1.0, 2.0]), None),)
    baselines = Table(("% mastered at K",), ("alp-gmm", "random"), (one, one))
    with_second = Table(("% mastered at K",), ("again-r", "alp-gmm"), (one, one))
    classroom = Table(("% mastered at K",), ("classroom-again", "alp-gmm"), (one, one))
    assert SECOND_RUNS_LEGEND not in format_report_table(baselines)
    assert SECOND_RUNS_LEGEND in format_report_table(with_second)
    assert SECOND_RUNS_LEGEND not in format_report_table(classroom)
