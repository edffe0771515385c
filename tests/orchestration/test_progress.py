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
