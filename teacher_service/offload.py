"""Run the updates that refit an ALP-GMM in worker processes, off the server's GIL.

An ALP-GMM refit (nine scikit-learn fits, ~100-150 ms) is mostly Python code that holds
the GIL, so inside the server it stalls every other student's requests, not just its own.
When the next update of a student will refit, the registry hands the teacher's encoded
state, the task and the return to a worker process, which rebuilds the teacher, applies
the update and sends the new state back; the server then loads it (a few ms). Teachers
are deterministic, so the result is bit-for-bit what the in-process update would give;
the student's lock is held meanwhile, so its own requests still wait their turn.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from teacher_service.teachers import Teacher, decode_state, encode_state, make_teacher

__all__ = ["RefitPool", "will_refit"]

log = logging.getLogger("teacher_service")


def will_refit(teacher: Teacher) -> bool:
    """True when the next ``update`` of ``teacher`` will fit a new GMM."""
    alp_gmm = getattr(teacher, "alp_gmm", teacher)  # AGAIN wraps an ALP-GMM
    history = getattr(alp_gmm, "history", None)
    fit_rate = getattr(alp_gmm, "fit_rate", None)
    if history is None or not isinstance(fit_rate, int) or fit_rate <= 0:
        return False
    return (len(history) + 1) % fit_rate == 0


_PARENT_POLL_S = 1.0
_watchdog_started = False


def _init_worker(server_pid: int) -> None:
    from teacher_service.threads import limit_threads

    # The same single BLAS thread as the server: identical floating-point results.
    limit_threads(1, include_torch=False)
    _watch_parent(server_pid)


def _warm_up() -> None:
    """A no-op task: finishing it proves the worker has imported everything."""


def _watch_parent(server_pid: int) -> None:
    """Exit when the server dies, even by ``kill -9`` (no shutdown reaches the pool then).

    Without this, a killed server leaves its refit workers running forever, re-parented
    to init. Polling the parent id is portable and immune to which thread spawned us; the
    server's pid comes from the server itself, because a worker still importing when the
    server dies would otherwise take its new parent (init) for the server.
    """
    global _watchdog_started
    if _watchdog_started:
        return
    _watchdog_started = True

    def watch() -> None:
        while os.getppid() == server_pid:
            time.sleep(_PARENT_POLL_S)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _update(build: dict[str, Any], state: bytes, task: np.ndarray, reward: float) -> bytes:
    teacher = make_teacher(**build)
    teacher.load_state_dict(decode_state(state))
    teacher.update(task, reward)
    return encode_state(teacher.state_dict())


class RefitPool:
    """``workers`` processes that apply refitting updates."""

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ValueError(f"a refit pool needs at least one worker, got {workers}")
        self._pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=mp.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        # Start the workers now (their imports take a second or two, in parallel with the
        # registry's reload), not at the first refit.
        self._warmups = [self._pool.submit(_warm_up) for _ in range(workers)]

    def ready(self) -> bool:
        """True once every worker has started (until then, refits run in-process)."""
        return all(f.done() for f in self._warmups)

    def update(
        self, teacher: Teacher, build: dict[str, Any], task: np.ndarray, reward: float
    ) -> None:
        """``teacher.update(task, reward)``, computed in a worker; ValueError leaves it as is."""
        if not self.ready():  # workers still importing: do not make this student wait
            teacher.update(task, reward)
            return
        state = encode_state(teacher.state_dict())
        try:
            new_state = self._pool.submit(_update, build, state, task, reward).result()
        except (BrokenProcessPool, RuntimeError):
            # A worker died (or the pool is shutting down): refit here rather than fail.
            log.warning("refit worker unavailable; refitting in the server process")
            teacher.update(task, reward)
            return
        teacher.load_state_dict(decode_state(new_state))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
