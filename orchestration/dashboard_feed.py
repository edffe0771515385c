"""What the experiment page of ``classroom run --http`` shows, read from the run folders.

:class:`ExperimentFeed` is the :class:`teacher_service.dashboard.ExperimentSource` of an
experiment: the embedded teacher server's dashboard calls :meth:`ExperimentFeed.snapshot`
on a worker thread every few seconds while an experiment page is open (never
otherwise). It reads what the driver and the workers write anyway: each stage's state
from its run's checkpoint and progress files (done: as on resume, ``stage_done``;
running: the run has spent budget past the stage's start; queued otherwise; a failed
stage shows where it stopped), each run's test-score curve from its ``metrics.jsonl``,
and Table 1 as ``classroom report`` builds it from the folder, over the runs evaluated
so far.
"""

from __future__ import annotations

import threading
from typing import Any

from orchestration.graph import RunGraph
from orchestration.layout import ExperimentFolder
from orchestration.results import stage_done
from orchestration.spec import ExperimentSpec

__all__ = ["ExperimentFeed"]


class ExperimentFeed:
    """The run graph's progress, the test-score curves and Table 1 as it fills."""

    def __init__(self, spec: ExperimentSpec, graph: RunGraph, out: ExperimentFolder) -> None:
        self.spec, self.graph, self.out = spec, graph, out
        self._lock = threading.Lock()
        self._signature: tuple[Any, ...] | None = None
        self._table = ""

    def snapshot(self) -> dict[str, Any]:
        with self._lock:  # one reader at a time: the table is cached between them
            return self._snapshot()

    def _snapshot(self) -> dict[str, Any]:
        stages = []
        for stage in self.graph.stages.values():
            folder = self.out.run(stage.run_id)
            used = folder.used()
            base = stage.stop_at - stage.cost
            if stage_done(folder, stage):
                state = "done"
            elif used > base:
                state = "running"
            else:
                state = "queued"
            spent = max(0, min(stage.stop_at, used) - base)
            stages.append(
                {
                    "key": stage.key,
                    "run_id": stage.run_id,
                    "state": state,
                    "used": spent,
                    "cost": stage.cost,
                }
            )
        curves, signature = [], []
        for run in self.graph.runs.values():
            rows = self.out.run(run.run_id).read_metrics()
            signature.append(len(rows))
            if rows:
                curves.append(
                    {
                        "run_id": run.run_id,
                        "condition": run.condition.label,
                        "used": [int(r["used"]) for r in rows],
                        "score": [float(r["score"]) for r in rows],
                    }
                )
        if tuple(signature) != self._signature:
            self._signature = tuple(signature)
            self._table = self._build_table() if curves else ""
        return {
            "name": self.spec.name,
            "unit": self.spec.unit,
            "stages": stages,
            "curves": curves,
            "table": self._table,
        }

    def _build_table(self) -> str:
        from orchestration.folder_report import load_folder
        from orchestration.table import build_table, format_report_table

        try:
            return format_report_table(build_table([load_folder(self.out.path)]))
        except Exception as error:  # a half-written folder: say so, try again next time
            self._signature = None
            return f"Table 1 is not ready yet ({type(error).__name__}: {error})"
