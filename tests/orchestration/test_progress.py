"""The progress display: plain log lines off a terminal, one redrawn line on one."""

from __future__ import annotations

import io

from orchestration.progress import Progress, Snapshot, format_duration


def _snap(**kw):
    values = dict(done=3, running=2, queued=5, failed=0, used=500.0, total=1000.0, unit="episodes")
    values.update(kw)
    return Snapshot(**values)


def test_plain_lines_when_not_a_terminal():
    out = io.StringIO()
    progress = Progress(out, interactive=False, log_every_s=3600)
    progress.update(_snap(used=0.0))
    progress.update(_snap())  # throttled
    progress.event("done random.s00:baseline")
    progress.close(_snap(done=10, running=0, queued=0, used=1000.0))
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and "\r" not in out.getvalue()
    assert lines[0].startswith("runs 3 done, 2 running, 5 queued | 0/1.0k episodes (0%)")
    assert lines[1] == "done random.s00:baseline"
    assert "ETA 0s" in lines[2] and "(100%)" in lines[2]


def test_the_line_shows_the_rate_measured_since_the_command_started():
    now = [100.0]
    progress = Progress(io.StringIO(), interactive=False, clock=lambda: now[0])
    assert " at " not in progress.line(_snap(used=200.0))  # nothing measured yet
    now[0] = 104.0
    line = progress.line(_snap(used=2600.0, total=10_000.0))
    assert "2.6k/10.0k episodes (26%) at 600/s |" in line  # (2600 - 200) / 4 s
    assert "ETA 12s" in line  # 7,400 to go at 600/s


def test_terminal_redraws_one_line():
    out = io.StringIO()
    progress = Progress(out, interactive=True)
    progress.update(_snap(scores={"alp-gmm.s00": 42.0}))
    progress.update(_snap(failed=1))
    assert out.getvalue().count("\r\x1b[2K") == 2
    assert "alp-gmm.s00=42%" in out.getvalue() and "1 failed" in out.getvalue()


def test_durations():
    assert format_duration(59) == "59s"
    assert format_duration(61) == "1m01s"
    assert format_duration(3 * 3600 + 120) == "3h02m"
    assert format_duration(float("inf")) == "?"
