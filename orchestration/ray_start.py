"""Starting a local Ray on a loaded machine: one retry after a slow start.

Ray gives its raylet a fixed 30 s to register with the GCS (``ray._private.node``:
"The current node timed out during startup"); on a 2-core machine busy with other work
that is seen now and then, by ``classroom run`` and by the test suite alike. The failed
start's processes are this process's children: they are ended by pid (never ``ray stop``,
which stops every Ray on the machine) before the one retry.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

__all__ = ["start_ray"]

T = TypeVar("T")


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid``, from /proc (no psutil here)."""
    parents: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def start_ray(start: Callable[[], T]) -> T:
    """``start()`` (a ``ray.init`` or a ``Cluster``), retried once if Ray's start times
    out; the first try's processes are killed before the second."""
    import ray  # here: importing this module must not import Ray

    before = _descendants(os.getpid())
    try:
        return start()
    except Exception as error:  # Ray raises a bare Exception for the time-out
        if "timed out during startup" not in str(error):
            raise
    ray.shutdown()
    for pid in _descendants(os.getpid()) - before:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return start()
