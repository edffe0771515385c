"""Keeping a large pool out of Python's cyclic garbage collector (issue 26).

A classroom's pool of elders lives as long as the service, and each elder is some twenty
objects the collector tracks (its prior's GMMs, their tuples and lists). A full
collection walks every tracked object with the whole process held, event loop included:
with 10,000 elders that took 0.35 s on this project's 2-core machine, and one came
whenever enough new objects had piled up, so any request could meet it. A registry that
opens a large pool therefore moves everything alive once it is loaded into the
collector's permanent generation (``gc.freeze``, after one collection so that no
garbage is kept), and gives it back when it closes (``gc.unfreeze``). Reference
counting still frees a frozen object the moment nothing refers to it (an elder of a
deleted classroom, say); only cycles among them would wait until the close.

While the pool is read, the collector is paused (:func:`paused`): every object made then
lives on, and the collections that tens of thousands of new objects set off found
nothing to free; they were a third of a restart's time.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["FREEZE_FROM_ELDERS", "freeze_loaded", "paused", "unfreeze"]

FREEZE_FROM_ELDERS = 1000
"""Below this, a full collection of the pool's objects takes a few milliseconds."""


def freeze_loaded(elders: int) -> bool:
    """Keep what is alive now out of later collections if the pool holds ``elders`` of
    at least :data:`FREEZE_FROM_ELDERS`; whether it did (to pass to :func:`unfreeze`)."""
    if elders < FREEZE_FROM_ELDERS:
        return False
    gc.collect()
    gc.freeze()
    return True


def unfreeze(frozen: bool) -> None:
    """Give the frozen objects back to the collector (a registry that froze, closing)."""
    if frozen:
        gc.unfreeze()


@contextmanager
def paused() -> Iterator[None]:
    """No automatic collection inside (loading what lives as long as the service); the
    collector is as it was after it."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
