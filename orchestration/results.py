"""Reading a results folder: per-run scores, their summary, stage completion.

Table 1 itself is built from them by :mod:`orchestration.table`.

The folder's layout is :mod:`orchestration.layout` (``OUT/``) and
:mod:`student_worker.run_folder` (``OUT/runs/<run id>/``).
"""

from __future__ import annotations

import math
from typing import Any

from orchestration.graph import FIRST, RunGraph, Stage
from orchestration.layout import ExperimentFolder
from orchestration.spec import ExperimentSpec
from student_worker.run_folder import RunFolder

__all__ = ["run_scores", "stage_done", "summarise"]


def stage_done(folder: RunFolder, stage: Stage) -> bool:
    """True when the run's checkpoint is at or past the stage's stop (and, for a first
    run, its prior and ``half`` learner exist)."""
    state = folder.read_state()
    if state is None or state.used < stage.stop_at:
        return False
    if stage.kind == FIRST:
        return state.milestone_done and folder.has_prior()
    return True


def run_scores(folder: RunFolder, half: int) -> dict[str, float]:
    """Score at K/2 (first evaluation at or after it) and at the run's end; walkers also
    their mean test return at the run's first evaluation and at its end."""
    rows = folder.read_metrics()
    if not rows:
        return {"half": math.nan, "final": math.nan, "used": 0}
    at_half = next((r["score"] for r in rows if r["used"] >= half), math.nan)
    scores = {"half": float(at_half), "final": float(rows[-1]["score"]), "used": rows[-1]["used"]}
    if "mean_return" in rows[-1]:  # the walker: progress shows in returns before mastery
        scores["start_return"] = float(rows[0]["mean_return"])
        scores["final_return"] = float(rows[-1]["mean_return"])
    return scores


def summarise(spec: ExperimentSpec, graph: RunGraph, out: ExperimentFolder) -> dict[str, Any]:
    """Per condition, per seed: scores at K/2 (baselines and ALP-GMM) and at the end."""
    table: dict[str, Any] = {}
    for run in graph.runs.values():
        if not run.reported:
            continue
        scores = run_scores(out.run(run.run_id), spec.half)
        if run.condition.is_second_run:
            scores["half"] = math.nan  # a second run starts at K/2
        entry = table.setdefault(run.condition.label, {})
        entry[str(run.seed_id)] = scores
    return table
