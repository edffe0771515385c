"""The classroom study's part of a report: the pool, the choices, and the effect.

Read from the run folders only (:mod:`orchestration.folder_report`): each elder's final
score (``metrics.jsonl``), each classroom-again student's pre-test row
(``assessments.jsonl``: the elder the service chose and the neighbours' distances).
"""

from __future__ import annotations

import numpy as np

from orchestration.folder_report import FolderReport
from orchestration.results import run_scores
from orchestration.spec import FIRST_RUN
from orchestration.statistics import cell

__all__ = ["classroom_lines"]


def classroom_lines(report: FolderReport) -> list[str]:
    """Markdown lines: does the classroom help, and did the service choose well?"""
    spec = report.spec
    if spec.classroom is None:
        return []
    runs = report.graph.runs
    lines = ["## Classroom teaching\n", _effect_intro(report), ""]
    lines += [*_effect_lines(report), ""]
    lines += ["| elders' kind | finished | % mastered at K |", "|---|---|---|"]
    for kind in spec.classroom.kinds:
        elders = [r for r in runs.values() if r.elder and r.kind == kind]
        scores = [
            run_scores(report.run_folder(r), spec.half)["final"]
            for r in elders
            if report.finished.get(r.run_id)
        ]
        lines.append(f"| {kind} | {len(scores)}/{len(elders)} | {cell(scores).text()} |")
    lines.append("")
    lines += _choice_lines(report)
    return lines


def _effect_intro(report: FolderReport) -> str:
    study = report.spec.classroom
    assert study is not None
    elders = len(study.kinds) * study.elders_per_kind
    return (
        f"A classroom of {elders} elders ({study.elders_per_kind} of each kind "
        f"{', '.join(study.kinds)}) trained under ALP-GMM; new students of a random kind "
        f"({', '.join(study.drawn_kinds)}), pre-test after {study.pretrain_episodes} "
        f"episodes on a {study.pretest_grid}-point grid per dimension. Difference of the mean "
        "% mastered at K from ALP-GMM's (Welch's t-test):"
    )


def _effect_lines(report: FolderReport) -> list[str]:
    reference = report.values(FIRST_RUN)
    lines = []
    for condition in report.spec.ordered_conditions():
        if condition.algorithm == FIRST_RUN:
            continue
        values = report.values(condition.label)
        c = cell(values, reference)
        if c.n == 0 or reference.size == 0:
            lines.append(f"- {condition.label}: no finished seeds to compare yet")
            continue
        diff = float(np.nanmean(values) - np.nanmean(reference))
        p = "n/a" if np.isnan(c.p) else f"{c.p:.2g}"
        lines.append(
            f"- {condition.label}: {diff:+.1f} points ({c.text()} against "
            f"{cell(reference).text()}; p = {p}; {c.n} seeds)"
        )
    return lines


def _choice_lines(report: FolderReport) -> list[str]:
    runs = report.graph.runs
    kind_of = {r.run_id: r.kind for r in runs.values() if r.elder}
    lines = []
    for condition in report.spec.ordered_conditions():
        if not condition.is_classroom:
            continue
        same, distances, chosen = 0, [], 0
        students = [r for r in runs.values() if r.condition == condition]
        for run in students:
            rows = [a for a in report.run_folder(run).read_assessments() if a["kind"] == "pretest"]
            if not rows or not rows[0]["elder"]:
                continue
            elder = rows[0]["elder"]
            chosen += 1
            same += kind_of.get(elder) == run.kind
            distances += [d for name, d, _ in rows[0]["neighbours"] if name == elder]
        if not chosen:
            lines.append(f"- {condition.label}: no pre-test taken yet")
            continue
        lines.append(
            f"- {condition.label}: the service chose an elder of the student's own kind for "
            f"{same} of {chosen} students (mean distance of the chosen elder's pre-test "
            f"profile {np.mean(distances):.2f})"
        )
    return lines
