"""The dashboard's HTML: the page shells and the fragments the live streams fill in.

Every value from the service is escaped (:func:`html.escape`); ids are also URL-quoted.
A page is a shell whose ``<main data-stream=...>`` names its event stream and whose
``id="part-NAME"`` elements receive the stream's parts (``static/dashboard.js``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from html import escape
from typing import Any
from urllib.parse import quote

from teacher_service.models import ClassroomChoice, ClassroomInfo, CurriculumView, TeacherSpec

__all__ = [
    "classrooms_page",
    "classrooms_table",
    "experiment_page",
    "experiment_summary",
    "login_page",
    "markdown_table",
    "message_page",
    "pool_choice",
    "student_info",
    "student_page",
    "student_url",
]


_SHEET = '<link rel=stylesheet href="/static/dashboard.css">'
_STYLE = (
    "<style>body{font-family:system-ui,sans-serif;margin:0}header{background:#243447;"
    "color:#fff;padding:.5em 1em}header a{color:#cde}main{padding:.5em 1.5em}"
    ".error{color:#a33}</style>"
)
"""Pages without scripts (the login form: no token yet) carry their few styles inline."""


def student_url(classroom_id: str, student_id: str) -> str:
    return f"/students/{quote(classroom_id, safe='')}/{quote(student_id, safe='')}"


def _layout(title: str, body: str, experiment: bool, scripts: bool = True) -> str:
    nav = '<a href="/">Classrooms</a>'
    if experiment:
        nav += ' <a href="/experiment">Experiment</a>'
    head_scripts = (
        '<script src="/static/plotly.min.js"></script>'
        '<script src="/static/dashboard.js" defer></script>'
        if scripts
        else ""
    )
    return (
        "<!doctype html><html lang=en><head><meta charset=utf-8>"
        f"<title>{escape(title)} - classroom</title>"
        '<meta name=viewport content="width=device-width, initial-scale=1">'
        f"{_STYLE if not scripts else _SHEET}{head_scripts}</head>"
        f"<body><header><strong>classroom</strong> {nav}"
        '<span id="live-status" class="status">connecting</span></header>'
        f"{body}</body></html>"
    )


def classrooms_page(experiment: bool) -> str:
    body = (
        '<main data-stream="/stream/classrooms"><h1>Classrooms</h1>'
        '<div id="part-classrooms" class="html">loading</div></main>'
    )
    return _layout("Classrooms", body, experiment)


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}/s"


def _clock(seconds: float | None) -> str:
    return "-" if seconds is None else time.strftime("%H:%M:%S", time.localtime(seconds))


def classrooms_table(rooms: Sequence[ClassroomInfo], activity: Any) -> str:
    """Each classroom with its students: teacher, episodes, last report, rate, status."""
    if not rooms:
        return "<p>No classroom yet.</p>"
    out = []
    for room in rooms:
        spec = room.spec
        box = ", ".join(
            f"{escape(n)} [{lo:g}, {hi:g}]"
            for n, lo, hi in zip(spec.names, spec.low, spec.high, strict=True)
        )
        out.append(
            f'<section class="classroom" data-classroom="{escape(spec.classroom_id)}">'
            f"<h2>{escape(spec.classroom_id)}</h2><p class=meta>{box}; returns "
            f"[{spec.reward_range[0]:g}, {spec.reward_range[1]:g}]; "
            f"{len(room.students)} students</p>"
        )
        if not room.students:
            out.append("<p>No student yet.</p></section>")
            continue
        out.append(
            "<table><thead><tr><th>student</th><th>teacher</th><th>episodes</th>"
            "<th>tasks issued</th><th>last report</th><th>rate</th><th>status</th></tr>"
            "</thead><tbody>"
        )
        for info in room.students:
            key = (spec.classroom_id, info.student_id)
            status, detail = activity.status(key, info.unavailable)
            pool = " <span class=tag>in pool</span>" if info.in_pool else ""
            prior = (
                f" <span class=tag>prior {escape(info.prior_origin)}</span>"
                if info.prior_origin
                else ""
            )
            out.append(
                f'<tr class="student {status}" data-student="{escape(info.student_id)}">'
                f'<td><a href="{student_url(*key)}">{escape(info.student_id)}</a>{pool}</td>'
                f"<td>{escape(info.teacher.algorithm)} (seed {info.teacher.seed}){prior}</td>"
                f'<td class="episodes">{info.episodes}</td><td>{info.tasks_issued}</td>'
                f"<td>{_clock(activity.last_report.get(key))}</td>"
                f"<td>{_rate(activity.rate(key))}</td>"
                f'<td><span class="badge {status}">{status}</span> {escape(detail)}</td></tr>'
            )
        out.append("</tbody></table></section>")
    return "".join(out)


def student_page(
    classroom_id: str,
    student_id: str,
    names: Sequence[str],
    pair: tuple[int, int],
    experiment: bool,
) -> str:
    url = student_url(classroom_id, student_id)
    selects = ""
    if len(names) > 2:
        options = []
        for axis, chosen in (("x", pair[0]), ("y", pair[1])):
            choices = "".join(
                f'<option value="{i}"{" selected" if i == chosen else ""}>{escape(n)}</option>'
                for i, n in enumerate(names)
            )
            options.append(f'<label>{axis} <select data-axis="{axis}">{choices}</select></label>')
        selects = f'<div class="pair">{" ".join(options)}</div>'
    body = (
        f'<main data-stream="/stream{url}?x={pair[0]}&amp;y={pair[1]}">'
        f"<h1>{escape(student_id)} <small>in {escape(classroom_id)}</small></h1>{selects}"
        '<div class="grid">'
        '<section class="wide"><h2>Task space</h2>'
        '<div id="part-tasks" class="figure"></div></section>'
        '<section><h2>Curriculum</h2><div id="part-info" class="html"></div>'
        '<div id="part-pool" class="html"></div></section>'
        '<section><h2>Returns</h2><div id="part-returns" class="figure"></div></section>'
        '<section><h2>History</h2><div id="part-history" class="figure"></div></section>'
        '<section><div id="part-inlist" class="figure"></div></section>'
        "</div></main>"
    )
    return _layout(f"{student_id} in {classroom_id}", body, experiment)


def _number(value: float) -> str:
    return f"{value:.4g}" if math.isfinite(value) else "-"


def _rows(items: Iterable[tuple[str, str]]) -> str:
    return "".join(f"<tr><th>{escape(k)}</th><td>{v}</td></tr>" for k, v in items)


def student_info(view: CurriculumView, teacher: TeacherSpec, prior_origin: str) -> str:
    """The curriculum in numbers: teacher, episodes, fits, mixture, IN position."""
    state = view.state
    items = [
        ("teacher", f"{escape(teacher.algorithm)} (seed {teacher.seed})"),
        ("episodes", f'<span id="episodes">{state.episodes}</span>'),
        ("tasks issued", str(view.tasks_issued)),
        ("curriculum version", str(view.version)),
        ("ALP-GMM fits", str(state.fit_count)),
        ("random tasks", f"{100 * state.random_ratio:.0f}%"),
        ("Gaussians", f'<span id="gaussians">{len(state.gaussians)}</span>'),
    ]
    if state.in_length is not None and state.in_index is not None:
        items.append(("IN position", f"{state.in_index + 1} of {state.in_length}"))
    if prior_origin:
        items.append(("prior", escape(prior_origin)))
    items.extend((f"{k}", _number(v)) for k, v in sorted(state.extra.items()))
    return f"<table class=kv>{_rows(items)}</table>"


def pool_choice(choice: ClassroomChoice | None) -> str:
    """A classroom-again student's pool and the elder it chose at its pre-test."""
    if choice is None:
        return ""
    if not choice.elder:
        due = "due now" if choice.pretest_due else f"after {choice.pretrain_episodes} episodes"
        return (
            f"<h3>Pool choice</h3><p>{len(choice.elders)} elders in its classroom, k = {choice.k}; "
            f"the pre-test is {due}.</p>" + _excluded(choice)
        )
    rows = "".join(
        f'<tr class="{"chosen" if n.elder == choice.elder else ""}"><td>{escape(n.elder)}</td>'
        f"<td>{n.distance:.3f}</td><td>{n.score:.2f}</td></tr>"
        for n in choice.neighbours
    )
    return (
        f'<h3>Pool choice</h3><p>Chose <strong id="elder">{escape(choice.elder)}</strong> at '
        f"episode {choice.pretest_episode} among the {choice.k} nearest of "
        f"{len(choice.elders)} elders:</p><table><thead><tr><th>elder</th><th>distance</th>"
        f"<th>score</th></tr></thead><tbody>{rows}</tbody></table>" + _excluded(choice)
    )


def _excluded(choice: ClassroomChoice) -> str:
    if not choice.excluded:
        return ""
    items = "".join(
        f"<li>{escape(elder)}: {escape(why)}</li>" for elder, why in sorted(choice.excluded.items())
    )
    return f"<p>Left out of its classroom:</p><ul>{items}</ul>"


def experiment_page() -> str:
    body = (
        '<main data-stream="/stream/experiment"><h1>Experiment</h1>'
        '<div id="part-summary" class="html"></div><div class="grid">'
        '<section><h2>Run graph</h2><div id="part-stages" class="figure"></div></section>'
        '<section><h2>Test scores</h2><div id="part-scores" class="figure"></div></section>'
        '<section class="wide"><h2>Table 1 so far</h2><div id="part-table" class="html"></div>'
        "</section></div></main>"
    )
    return _layout("Experiment", body, experiment=True)


def experiment_summary(snapshot: dict[str, Any]) -> str:
    counts: dict[str, int] = {}
    for stage in snapshot["stages"]:
        counts[stage["state"]] = counts.get(stage["state"], 0) + 1
    used = sum(
        min(s["used"], s["cost"]) if s["state"] != "done" else s["cost"] for s in snapshot["stages"]
    )
    total = sum(s["cost"] for s in snapshot["stages"]) or 1
    parts = ", ".join(f"{counts.get(k, 0)} {k}" for k in ("done", "running", "queued", "failed"))
    return (
        f"<p><strong>{escape(str(snapshot['name']))}</strong>: {len(snapshot['stages'])} stages "
        f"({parts}); {100 * used / total:.0f}% of the budget spent.</p>"
    )


def markdown_table(text: str) -> str:
    """A markdown table (Table 1 as ``classroom report`` writes it) as an HTML table;
    lines that are not table rows become paragraphs."""
    if not text.strip():
        return "<p>No evaluation yet.</p>"
    out: list[str] = []
    rows: list[list[str]] = []

    def flush() -> None:
        if not rows:
            return
        head, *body = rows
        body = [r for r in body if not all(set(c.strip()) <= set("-: ") for c in r)]
        out.append(
            "<table><thead><tr>"
            + "".join(f"<th>{escape(c.strip())}</th>" for c in head)
            + "</tr></thead><tbody>"
            + "".join(
                "<tr>" + "".join(f"<td>{escape(c.strip())}</td>" for c in r) + "</tr>" for r in body
            )
            + "</tbody></table>"
        )
        rows.clear()

    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("|") and stripped.endswith("|"):
            rows.append(stripped[1:-1].split("|"))
            continue
        flush()
        if stripped:
            out.append(f"<p>{escape(stripped)}</p>")
    flush()
    return "".join(out)


def login_page(next_path: str, failed: bool) -> str:
    note = "<p class=error>That token is not this service's.</p>" if failed else ""
    body = (
        "<main><h1>Token needed</h1><p>This teacher service was started with "
        "<code>--token-file</code>: give its token to watch it.</p>"
        f'{note}<form method=post action="/login"><input type=hidden name=next '
        f'value="{escape(next_path)}"><input type=password name=token autocomplete=off '
        'placeholder="token" autofocus> <button type=submit>Watch</button></form></main>'
    )
    return _layout("Token needed", body, experiment=False, scripts=False)


def message_page(title: str, text: str) -> str:
    body = f"<main><h1>{escape(title)}</h1><p>{escape(text)}</p></main>"
    return _layout(title, body, experiment=False, scripts=False)
