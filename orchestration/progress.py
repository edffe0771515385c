"""The live progress display of ``classroom run``.

On a terminal: one status line redrawn in place (runs done / running / queued, budget
spent, the rate measured since this command started, the latest scores, ETA), with
event lines (a run finished, failed) printed above
it. Elsewhere (a log file, ``ray job logs``): the same status as a plain line every
``log_every_s`` seconds, and the event lines.
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

__all__ = ["Progress", "Snapshot", "format_duration"]


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    whole = round(seconds)
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    if minutes:
        return f"{minutes}m{secs:02d}s"
    return f"{secs}s"


def _count(value: float) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if value >= size:
            return f"{value / size:.1f}{unit}"
    return f"{int(value)}"


@dataclass
class Snapshot:
    """What the orchestrator knows at one moment."""

    done: int
    running: int
    queued: int
    failed: int
    used: float
    """Budget units spent over all stages (finished and running)."""
    total: float
    """Budget units of the whole experiment."""
    unit: str
    scores: dict[str, float] = field(default_factory=dict)
    """Latest score per running or recently finished run."""


class Progress:
    def __init__(
        self,
        stream: TextIO | None = None,
        interactive: bool | None = None,
        log_every_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream or sys.stderr
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self.log_every_s = log_every_s
        self._clock = clock
        self.started = clock()
        self._start_used: float | None = None
        self._last_log = -math.inf
        self._drawn = False

    def line(self, snap: Snapshot) -> str:
        elapsed = self._clock() - self.started
        if self._start_used is None:
            self._start_used = snap.used
        gained = snap.used - self._start_used
        # This machine's own speed, measured as it runs (a resume counts from where it
        # started): the times quoted in the README come from other CPUs.
        rate = f" at {_count(gained / elapsed)}/s" if gained > 0 and elapsed > 0 else ""
        remaining = snap.total - snap.used
        eta = remaining * elapsed / gained if gained > 0 else math.inf
        if snap.done and not snap.running and not snap.queued:
            eta = 0.0
        pct = 100.0 * snap.used / snap.total if snap.total else 100.0
        best = ""
        if snap.scores:
            shown = sorted(snap.scores.items())[-3:]
            best = "  scores " + " ".join(f"{k}={v:.0f}%" for k, v in shown)
        failed = f", {snap.failed} failed" if snap.failed else ""
        return (
            f"runs {snap.done} done, {snap.running} running, {snap.queued} queued{failed} | "
            f"{_count(snap.used)}/{_count(snap.total)} {snap.unit} ({pct:.0f}%){rate} | "
            f"elapsed {format_duration(elapsed)}, ETA {format_duration(eta)}{best}"
        )

    def update(self, snap: Snapshot, force: bool = False) -> None:
        text = self.line(snap)
        if self.interactive:
            width = shutil.get_terminal_size((120, 20)).columns
            self.stream.write("\r\x1b[2K" + text[: width - 1])
            self.stream.flush()
            self._drawn = True
            return
        now = self._clock()
        if force or now - self._last_log >= self.log_every_s:
            self._last_log = now
            self.stream.write(text + "\n")
            self.stream.flush()

    def event(self, message: str) -> None:
        if self.interactive and self._drawn:
            self.stream.write("\r\x1b[2K")
        self.stream.write(message + "\n")
        self.stream.flush()

    def close(self, snap: Snapshot | None = None) -> None:
        if snap is not None:
            self.update(snap, force=True)
        if self.interactive and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
