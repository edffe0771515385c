"""What one experiment folder holds, read for a report: its spec, runs and scores.

:func:`load_folder` reads only the folder (see :mod:`orchestration.layout`), so it works
on a finished experiment, on one still running and on a copy: a *finished* run is one
whose every stage is done (its checkpoint reached the stop, and a first run exported its
prior); the scores are those of finished runs only, and the runs that have not finished
are listed as *missing* with how far they got. Table 1 (:mod:`orchestration.table`), the
figures (:mod:`orchestration.figures`) and the report (:mod:`orchestration.report`) are
built from a :class:`FolderReport`.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestration.graph import Run, RunGraph, build_run_graph
from orchestration.layout import ExperimentFolder
from orchestration.priors import EmptyPrior, empty_priors
from orchestration.results import stage_done, summarise
from orchestration.spec import ExperimentSpec, spec_from_dict
from student_worker.run_folder import RunFolder

__all__ = ["FolderReport", "load_folder"]


@dataclass
class FolderReport:
    """What one experiment folder holds: its spec, its runs, which have finished."""

    out: Path
    spec: ExperimentSpec
    graph: RunGraph
    finished: dict[str, bool]
    """Run id -> every stage of the run is done."""
    summary: dict[str, dict[str, dict[str, float]]]
    """Condition label -> seed id -> scores (:func:`orchestration.results.run_scores`),
    finished runs only."""
    missing: dict[str, dict[int, int]] = field(default_factory=dict)
    """Condition label -> seed id -> budget units spent (0: not started), for every
    reported run that has not finished."""
    empty_priors: list[EmptyPrior] = field(default_factory=list)
    """Second runs whose teacher kept no Gaussian of their first run's prior (they ran
    as something else under their condition's label: :mod:`orchestration.priors`)."""

    @property
    def name(self) -> str:
        return self.spec.name

    def run_folder(self, run: Run) -> RunFolder:
        return ExperimentFolder(self.out).run(run.run_id)

    def values(self, label: str, key: str = "final") -> np.ndarray:
        rows = self.summary.get(label, {})
        return np.array([rows[s].get(key, np.nan) for s in sorted(rows, key=int)], dtype=np.float64)

    def finished_seeds(self, label: str) -> list[int]:
        return sorted(int(s) for s in self.summary.get(label, {}))

    @property
    def complete(self) -> bool:
        return not self.missing


def load_folder(out: str | Path) -> FolderReport:
    """Read an experiment folder (its ``experiment.toml`` and ``runs/``)."""
    folder = ExperimentFolder(out)
    path = folder.spec_file
    if not path.exists():
        raise ValueError(f"{out} is not an experiment folder: it has no experiment.toml")
    spec = spec_from_dict(tomllib.loads(path.read_text()))
    graph = build_run_graph(spec)
    stages_of: dict[str, list[Any]] = {}
    for stage in graph.stages.values():
        stages_of.setdefault(stage.run_id, []).append(stage)
    finished = {
        run_id: all(stage_done(folder.run(run_id), s) for s in stages)
        for run_id, stages in stages_of.items()
    }
    summary = summarise(spec, graph, folder)
    missing: dict[str, dict[int, int]] = {}
    for run in graph.runs.values():
        if not run.reported or finished[run.run_id]:
            continue
        label = run.condition.label
        summary.get(label, {}).pop(str(run.seed_id), None)
        used = folder.run(run.run_id).used()
        missing.setdefault(label, {})[run.seed_id] = used
    empty = empty_priors(spec, graph, folder)
    return FolderReport(folder.path, spec, graph, finished, summary, missing, empty)
