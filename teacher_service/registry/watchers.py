"""WatchCurriculum subscriptions of one student: a queue per watcher, fed on the loop;
and the report listeners of the live dashboard (:mod:`teacher_service.dashboard`)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from teacher_service.models import CurriculumView

__all__ = ["Watchers"]


class Watchers:
    """The watchers of one student. Every method runs on the registry's event loop."""

    def __init__(self) -> None:
        self._queues: dict[object, tuple[int, asyncio.Queue[CurriculumView | None]]] = {}
        self.listening: list[Callable[[], None]] = []
        """Called after every applied report of this student (a dashboard page is open on
        it). Empty, as it is while nobody watches, the report path pays one truthiness
        test: the callbacks only note that something changed (they run in the turn)."""

    def add(self, recent_limit: int) -> tuple[object, asyncio.Queue[CurriculumView | None]]:
        """A new watcher: its token (for :meth:`remove`) and the queue of its views; a
        None in the queue means the student went away (deleted, or the service closed)."""
        token = object()
        changes: asyncio.Queue[CurriculumView | None] = asyncio.Queue()
        self._queues[token] = (recent_limit, changes)
        return token, changes

    def remove(self, token: object) -> None:
        self._queues.pop(token, None)

    def notify(self, view_of: Callable[[int], CurriculumView]) -> None:
        """Give every watcher its new view (``view_of(recent_limit)``)."""
        for recent_limit, changes in self._queues.values():
            changes.put_nowait(view_of(recent_limit))

    def listen(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Call ``callback()`` after each report from now on; returns the call that stops it."""
        self.listening.append(callback)

        def stop() -> None:
            if callback in self.listening:
                self.listening.remove(callback)

        return stop

    def reported(self) -> None:
        """A report was applied: tell the listeners (see :attr:`listening`)."""
        for callback in tuple(self.listening):
            callback()

    def close(self) -> None:
        """Tell every watcher that the student is gone, and forget them."""
        for _, changes in self._queues.values():
            changes.put_nowait(None)
        self._queues.clear()
