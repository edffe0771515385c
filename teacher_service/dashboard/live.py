"""The live state behind the dashboard's pages, on the service's event loop.

Nothing here runs for a report while no page is open. A student page subscribes to its
student's feed (:class:`StudentFeed`), which opens a WatchCurriculum subscription of the
registry (:meth:`Registry.watch`: a view on every refit or curriculum advance) and adds a
report listener to the student's watchers: the listener only marks the feed dirty and
arms a timer, so that a student reporting 1,000 times a second costs one view and one
set of figures every :data:`PUSH_EVERY_S`, shared by all its open pages. The last page
closing removes both. The classrooms page reads the registry's catalogue
(:meth:`Registry.list_classrooms`, what ``ListClassrooms`` answers) once a second while it
is open; :class:`Activity` samples the same every :data:`ACTIVITY_EVERY_S` in the
background (per second of time, not per report) for the last report time and the rate.

Each update is a set of *parts* (a figure or an HTML fragment, keyed by the element they
fill), JSON-encoded once per feed and handed to every subscriber; a subscriber that falls
behind keeps only the latest version of each part (:class:`Subscriber`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any, Protocol

import numpy as np

from teacher_service.dashboard import figures, pages
from teacher_service.dashboard.introspect import (
    Fit,
    TeacherDetails,
    details_of,
    recorded_returns,
)
from teacher_service.errors import NotFoundError
from teacher_service.models import ClassroomInfo, CurriculumView

__all__ = [
    "ACTIVITY_EVERY_S",
    "LIVE_WITHIN_S",
    "MAX_FITS",
    "PUSH_EVERY_S",
    "Activity",
    "ExperimentSource",
    "Hub",
    "Subscriber",
    "parse_pair",
]

log = logging.getLogger("teacher_service.dashboard")

PUSH_EVERY_S = 1.0
"""At most one update per student this often (the classrooms page: every 2 s)."""
ACTIVITY_EVERY_S = 5.0
"""Sampling period of :class:`Activity` while no classrooms page is open."""
LIVE_WITHIN_S = 30.0
"""A student that reported within this many seconds is *live*, otherwise *idle*."""
RATE_WINDOW_S = 60.0
MAX_FITS = 100
"""Refits on the history slider (the latest)."""
MAX_CURVE = 2000
"""Points of a return curve; beyond, neighbouring points are averaged in pairs."""
EXPERIMENT_EVERY_S = 3.0
CLASSROOMS_EVERY_S = 2.0


class ExperimentSource(Protocol):
    """What ``classroom run`` gives its embedded dashboard: a snapshot of the experiment.

    :meth:`snapshot` runs on a worker thread (it may read run folders) and returns plain
    JSON values: ``name``, ``unit``, ``stages`` (dicts with ``key``, ``run_id``,
    ``state`` (done, running, queued, failed), ``used``, ``cost``), ``curves`` (dicts with
    ``run_id``, ``condition``, ``used``, ``score`` lists) and ``table`` (Table 1 as
    markdown, or ``""`` while no run has an evaluation)."""

    def snapshot(self) -> dict[str, Any]: ...


class Subscriber:
    """One open page's stream: the parts not sent yet, latest version of each."""

    def __init__(self) -> None:
        self._parts: dict[str, str] = {}
        self._ready = asyncio.Event()
        self.gone: str | None = None
        """Why the stream ends (the student was deleted, the service stops)."""

    def offer(self, parts: dict[str, str]) -> None:
        self._parts.update(parts)
        self._ready.set()

    def end(self, reason: str) -> None:
        self.gone = reason
        self._ready.set()

    async def next(self, timeout: float) -> dict[str, str] | None:
        """The parts that changed since the last call; None after ``timeout`` without any
        (or once :attr:`gone` is set and nothing is left)."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._ready.wait(), timeout)
        self._ready.clear()
        parts, self._parts = self._parts, {}
        return parts or None


def message(parts: dict[str, str]) -> str:
    """The JSON of one update from pre-encoded parts."""
    return '{"parts":{' + ",".join(f"{json.dumps(k)}:{v}" for k, v in parts.items()) + "}}"


def _figure(figure: dict[str, Any]) -> str:
    return json.dumps({"figure": figure}, separators=(",", ":"), allow_nan=False)


def _html(fragment: str) -> str:
    return json.dumps({"html": fragment}, separators=(",", ":"))


class _Ticker:
    """A task calling ``tick`` every ``period`` seconds while ``wanted()``."""

    def __init__(self, tick: Callable[[], Awaitable[None]], period: Callable[[], float]) -> None:
        self._tick, self._period = tick, period
        self._task: asyncio.Task[None] | None = None

    def ensure(self) -> None:
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self._run())

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()

    async def _run(self) -> None:
        while True:
            try:
                await self._tick()
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("dashboard update failed")
            await asyncio.sleep(self._period())


class Activity:
    """When each student last reported and how fast, from its episode count sampled over
    time (the service keeps no clock per report). Times are wall-clock seconds."""

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self._clock = clock
        self.since = clock()
        """When sampling began: a student idle since then shows as idle since then."""
        self._samples: dict[tuple[str, str], deque[tuple[float, int]]] = {}
        self.last_report: dict[tuple[str, str], float] = {}

    def observe(self, classrooms: list[ClassroomInfo]) -> None:
        now = self._clock()
        seen = set()
        for room in classrooms:
            for info in room.students:
                key = (room.classroom_id, info.student_id)
                seen.add(key)
                samples = self._samples.setdefault(key, deque())
                if samples and info.episodes != samples[-1][1]:
                    self.last_report[key] = now
                samples.append((now, info.episodes))
                while len(samples) > 2 and samples[1][0] <= now - RATE_WINDOW_S:
                    samples.popleft()
        for key in set(self._samples) - seen:  # deleted
            self._samples.pop(key, None)
            self.last_report.pop(key, None)

    def rate(self, key: tuple[str, str]) -> float | None:
        """Reports per second over the last minute (None before two samples)."""
        samples = self._samples.get(key)
        if not samples or len(samples) < 2:
            return None
        (t0, e0), (t1, e1) = samples[0], samples[-1]
        return (e1 - e0) / (t1 - t0) if t1 > t0 else None

    def status(self, key: tuple[str, str], unavailable: str) -> tuple[str, str]:
        """(status, detail): ``unavailable`` with its reason, ``live`` or ``idle``."""
        if unavailable:
            return "unavailable", unavailable
        last = self.last_report.get(key)
        now = self._clock()
        if last is not None and now - last <= LIVE_WITHIN_S:
            return "live", ""
        since = last if last is not None else self.since
        return "idle", f"no report since {time.strftime('%H:%M:%S', time.localtime(since))}"


class ReturnCurve:
    """The returns a feed has seen, by episode; at most :data:`MAX_CURVE` points."""

    def __init__(self) -> None:
        self.episodes = np.zeros(0)
        self.returns = np.zeros(0)
        self.last = 0
        """The newest episode number in the curve."""

    def seed(self, last_episode: int, returns: np.ndarray) -> None:
        """Start with older returns (episodes up to ``last_episode``), averaged in blocks
        to at most half of :data:`MAX_CURVE` points."""
        returns = np.asarray(returns, dtype=np.float64)
        if not len(returns) or last_episode < 1:
            return
        returns = returns[-last_episode:]
        numbers = np.arange(last_episode - len(returns) + 1, last_episode + 1, dtype=np.float64)
        block = max(1, -(-len(returns) // (MAX_CURVE // 2)))
        cut = len(returns) // block * block
        head = len(returns) - cut  # the oldest few that do not fill a block are dropped
        self.episodes = numbers[head:].reshape(-1, block).mean(axis=1)
        self.returns = returns[head:].reshape(-1, block).mean(axis=1)
        self.last = last_episode

    def add(self, view: CurriculumView) -> None:
        n = len(view.recent_rewards)
        first = view.state.episodes - n + 1  # recent episodes are the last n, oldest first
        numbers = np.arange(first, view.state.episodes + 1, dtype=np.float64)
        new = numbers > self.last
        if new.any():
            self.episodes = np.concatenate([self.episodes, numbers[new]])
            self.returns = np.concatenate([self.returns, view.recent_rewards[new]])
            self.last = int(numbers[-1])
        if len(self.returns) > MAX_CURVE:
            even = len(self.returns) // 2 * 2
            self.episodes = self.episodes[-even:].reshape(-1, 2).mean(axis=1)
            self.returns = self.returns[-even:].reshape(-1, 2).mean(axis=1)


class StudentFeed:
    """One watched student: its WatchCurriculum subscription, its report listener, and
    its pages grouped by the pair of dimensions they show."""

    def __init__(self, hub: Hub, classroom_id: str, student_id: str) -> None:
        self.hub = hub
        self.key = (classroom_id, student_id)
        self.groups: dict[tuple[int, int], set[Subscriber]] = {}
        self.curve = ReturnCurve()
        self.view: CurriculumView | None = None
        self.details = TeacherDetails()
        self.changes: list[Fit] = []
        """Curricula seen by this feed, for teachers without ALP-GMM refits."""
        self._student: Any = None
        self._watch: Any = None
        self._unlisten: Callable[[], None] | None = None
        self._follow: asyncio.Task[None] | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._flushing: asyncio.Task[None] | None = None
        self._curriculum_changed = True
        self.flushes = 0
        self._known_fits: dict[int, tuple[Any, Fit]] = {}
        self._curriculum_parts: dict[Any, dict[str, str]] = {}
        """Parts that change only with the curriculum, by pair (None: shared), and the
        ellipses of the current mixture by pair: built once per curriculum."""
        self._ellipses: dict[tuple[int, int], list[dict[str, Any]]] = {}
        self._alp_top: float | None = None

    async def start(self) -> None:
        """Subscribe to the registry (NotFoundError, DataLossError if it cannot)."""
        registry = self.hub.registry
        cid, sid = self.key
        self._watch = await registry.watch(cid, sid, registry.limits.recent_kept)
        self._student = self._watch.student
        self._unlisten = self._student.watchers.listen(self._reported)
        self._follow = asyncio.create_task(self._follow_changes())
        await self._refresh(curriculum=True, first=self._watch.view)

    def stop(self) -> None:
        if self._unlisten is not None:
            self._unlisten()
        if self._watch is not None:
            self._watch.cancel()
        for task in (self._follow, self._flushing):
            if task is not None:
                task.cancel()
        if self._timer is not None:
            self._timer.cancel()

    # -- pushes -------------------------------------------------------------------

    def _reported(self) -> None:  # in the student's turn, on every report: keep it tiny
        if self._timer is None:
            self._timer = asyncio.get_running_loop().call_later(PUSH_EVERY_S, self._due)

    def _due(self) -> None:
        self._timer = None
        if self._flushing is None or self._flushing.done():
            self._flushing = asyncio.create_task(self._refresh_logged())
        else:  # a refresh is running (waiting for the turn): try again later
            self._reported()

    async def _follow_changes(self) -> None:
        assert self._watch is not None
        while True:
            view = await self._watch.changes.get()
            if view is None:
                self.hub.end_feed(self, f"student {self.key[1]!r} is gone")
                return
            self._curriculum_changed = True
            self._reported()

    async def _refresh_logged(self) -> None:
        try:
            await self._refresh(curriculum=False)
        except asyncio.CancelledError:
            raise
        except Exception:  # the pages keep their last state; the next report tries again
            log.exception("dashboard: updating %s/%s failed", *self.key)

    async def _refresh(self, curriculum: bool, first: CurriculumView | None = None) -> None:
        curriculum = curriculum or self._curriculum_changed
        self._curriculum_changed = False
        student = self._student
        kept = self.hub.registry.limits.recent_kept
        known = self._known_fits
        details: TeacherDetails | None
        if first is not None:
            view = first
            async with student.turn:
                details = details_of(student.teacher, MAX_FITS, known)
                past = recorded_returns(student.teacher)
            if past is not None:  # the teacher's record, before the recent episodes
                low, high = student.classroom.reward_range
                before = view.state.episodes - len(view.recent_rewards)
                self.curve.seed(before, low + past[:before] * (high - low))
        else:
            async with student.turn:
                view = student.view(kept, kept)
                # The watch's view of a change may still be on its way: the version says.
                shown = self.view.version if self.view is not None else None
                curriculum = curriculum or view.version != shown
                details = details_of(student.teacher, MAX_FITS, known) if curriculum else None
        self.view = view
        if details is not None:
            self.details = details
        if curriculum:
            self._curriculum_parts.clear()
            self._ellipses.clear()
            self._alp_top = None
        self.curve.add(view)
        if curriculum and not self.details.fits:
            seen = Fit(view.state.episodes, view.state.gaussians)
            if view.state.gaussians and (not self.changes or self.changes[-1] != seen):
                self.changes.append(seen)
                del self.changes[:-MAX_FITS]
        self.flushes += 1
        shared = self._shared_parts(curriculum)
        for pair, subscribers in self.groups.items():
            parts = {**shared, **self._pair_parts(pair, curriculum)}
            for subscriber in subscribers:
                subscriber.offer(parts)

    # -- parts --------------------------------------------------------------------

    def _spec(self) -> Any:
        return self._student.classroom

    def _alp_max(self) -> float:
        """The top of the ALP colour scale: the highest ALP of the current mixture and of
        the history, so that the slider's colours compare (computed once per curriculum)."""
        if self._alp_top is None:
            alps = [g.alp for g in self.view.state.gaussians] if self.view else []
            for fit in self.details.fits or self.changes:
                alps.extend(g.alp for g in fit.gaussians)
            self._alp_top = max([a for a in alps if math.isfinite(a)] or [0.0])
        return self._alp_top

    def _shared_parts(self, curriculum: bool) -> dict[str, str]:
        assert self.view is not None
        spec = self._spec()
        parts = {
            "info": _html(
                pages.student_info(self.view, self._student.spec, self._student.prior_origin)
            ),
            "returns": _figure(
                figures.returns_figure(self.curve.episodes, self.curve.returns, spec.reward_range)
            ),
        }
        if curriculum:
            cached = self._curriculum_parts.get(None)
            if cached is None:
                in_list = self.details.in_list
                cached = self._curriculum_parts[None] = {
                    "inlist": _html("")
                    if in_list is None
                    else _figure(figures.in_list_figure(in_list)),
                    "pool": _html(pages.pool_choice(self.view.classroom_choice)),
                }
            parts.update(cached)
        return parts

    def _pair_parts(self, pair: tuple[int, int], curriculum: bool) -> dict[str, str]:
        assert self.view is not None
        spec, view = self._spec(), self.view
        alp_max = self._alp_max()
        ellipses = self._ellipses.get(pair)
        if ellipses is None:
            ellipses = self._ellipses[pair] = figures.ellipse_shapes(
                view.state.gaussians, pair, alp_max
            )
        parts = {
            "tasks": _figure(
                figures.task_space_figure(
                    spec.names,
                    spec.low,
                    spec.high,
                    pair,
                    view.recent_tasks,
                    view.recent_rewards,
                    spec.reward_range,
                    view.state.gaussians,
                    alp_max,
                    title=f"{len(view.recent_rewards)} recent tasks, episode {view.state.episodes}",
                    shapes=ellipses,
                )
            )
        }
        if curriculum:
            cached = self._curriculum_parts.get(pair)
            if cached is None:
                fits = self.details.fits or tuple(self.changes)
                history = figures.history_figure(
                    spec.names, spec.low, spec.high, pair, fits, alp_max
                )
                cached = self._curriculum_parts[pair] = {"history": _figure(history)}
            parts.update(cached)
        return parts

    def join(self, subscriber: Subscriber, pair: tuple[int, int]) -> None:
        self.groups.setdefault(pair, set()).add(subscriber)
        if self.view is not None:
            subscriber.offer({**self._shared_parts(True), **self._pair_parts(pair, True)})

    def leave(self, subscriber: Subscriber) -> bool:
        """Forget ``subscriber``; True when no page is left."""
        for pair, subscribers in list(self.groups.items()):
            subscribers.discard(subscriber)
            if not subscribers:
                del self.groups[pair]
        return not self.groups


class Hub:
    """Every live page of one dashboard, and what feeds them."""

    def __init__(self, registry: Any, clock: Callable[[], float] = time.time) -> None:
        self.registry = registry
        self.activity = Activity(clock)
        self.experiment: ExperimentSource | None = None
        self.feeds: dict[tuple[str, str], StudentFeed] = {}
        self._starting: dict[tuple[str, str], asyncio.Task[StudentFeed]] = {}
        self.classroom_pages: set[Subscriber] = set()
        self.experiment_pages: set[Subscriber] = set()
        self._last_classrooms: str | None = None
        self._last_experiment: dict[str, str] = {}
        self._activity = _Ticker(self._sample, self._activity_period)
        self._experiment = _Ticker(self._experiment_tick, lambda: EXPERIMENT_EVERY_S)
        self.closed = False

    def start(self) -> None:
        self._activity.ensure()

    def _activity_period(self) -> float:
        return CLASSROOMS_EVERY_S if self.classroom_pages else ACTIVITY_EVERY_S

    # -- students -----------------------------------------------------------------

    async def join_student(
        self, classroom_id: str, student_id: str, pair: tuple[int, int]
    ) -> Subscriber:
        """A stream of the student's page (NotFoundError, DataLossError)."""
        key = (classroom_id, student_id)
        feed = self.feeds.get(key)
        if feed is None:
            starting = self._starting.get(key)
            if starting is None:
                starting = asyncio.create_task(self._start_feed(classroom_id, student_id))
                self._starting[key] = starting
            try:
                feed = await asyncio.shield(starting)
            finally:
                if starting.done():
                    self._starting.pop(key, None)
        subscriber = Subscriber()
        feed.join(subscriber, pair)
        return subscriber

    async def _start_feed(self, classroom_id: str, student_id: str) -> StudentFeed:
        feed = StudentFeed(self, classroom_id, student_id)
        try:
            await feed.start()
        except BaseException:
            feed.stop()
            raise
        self.feeds[feed.key] = feed
        return feed

    def leave_student(self, key: tuple[str, str], subscriber: Subscriber) -> None:
        feed = self.feeds.get(key)
        if feed is not None and feed.leave(subscriber):
            feed.stop()
            del self.feeds[key]

    def end_feed(self, feed: StudentFeed, reason: str) -> None:
        for subscribers in feed.groups.values():
            for subscriber in subscribers:
                subscriber.end(reason)
        feed.groups.clear()
        feed.stop()
        self.feeds.pop(feed.key, None)

    # -- classrooms ---------------------------------------------------------------

    async def classrooms(self) -> list[ClassroomInfo]:
        rooms = await self.registry.list_classrooms()
        self.activity.observe(rooms)
        return list(rooms)

    async def _sample(self) -> None:
        rooms = await self.classrooms()
        if not self.classroom_pages:
            return
        fragment = _html(pages.classrooms_table(rooms, self.activity))
        if fragment != self._last_classrooms:
            self._last_classrooms = fragment
            for subscriber in self.classroom_pages:
                subscriber.offer({"classrooms": fragment})

    async def join_classrooms(self) -> Subscriber:
        subscriber = Subscriber()
        rooms = await self.classrooms()
        subscriber.offer({"classrooms": _html(pages.classrooms_table(rooms, self.activity))})
        self.classroom_pages.add(subscriber)
        self._activity.stop()  # restart at the faster pace
        self._activity = _Ticker(self._sample, self._activity_period)
        self._activity.ensure()
        return subscriber

    def leave_classrooms(self, subscriber: Subscriber) -> None:
        self.classroom_pages.discard(subscriber)

    # -- the experiment -----------------------------------------------------------

    async def experiment_parts(self) -> dict[str, str]:
        source = self.experiment
        if source is None:
            raise NotFoundError("this service runs no experiment")
        snapshot = await asyncio.get_running_loop().run_in_executor(None, source.snapshot)
        return {
            "summary": _html(pages.experiment_summary(snapshot)),
            "stages": _figure(figures.stages_figure(snapshot["stages"])),
            "scores": _figure(figures.scores_figure(snapshot["curves"], snapshot["unit"])),
            "table": _html(pages.markdown_table(snapshot["table"])),
        }

    async def _experiment_tick(self) -> None:
        if not self.experiment_pages:
            self._experiment.stop()
            return
        parts = await self.experiment_parts()
        changed = {k: v for k, v in parts.items() if self._last_experiment.get(k) != v}
        self._last_experiment.update(parts)
        if changed:
            for subscriber in self.experiment_pages:
                subscriber.offer(changed)

    async def join_experiment(self) -> Subscriber:
        parts = await self.experiment_parts()
        subscriber = Subscriber()
        subscriber.offer(parts)
        self.experiment_pages.add(subscriber)
        self._experiment.ensure()
        return subscriber

    def leave_experiment(self, subscriber: Subscriber) -> None:
        self.experiment_pages.discard(subscriber)

    # -- shutdown -----------------------------------------------------------------

    def close(self, reason: str = "the teacher service is stopping") -> None:
        self.closed = True
        self._activity.stop()
        self._experiment.stop()
        for task in self._starting.values():
            task.cancel()
        for feed in list(self.feeds.values()):
            self.end_feed(feed, reason)
        for subscriber in self.classroom_pages | self.experiment_pages:
            subscriber.end(reason)


def parse_pair(dim: int, x: str | None, y: str | None) -> tuple[int, int]:
    """The dimensions a page shows: (0, 1) by default; NotFoundError if out of range."""
    try:
        pair = (int(x) if x is not None else 0, int(y) if y is not None else min(1, dim - 1))
    except ValueError:
        raise NotFoundError("dimensions are integers") from None
    if not all(0 <= d < dim for d in pair):
        raise NotFoundError(f"the task space has {dim} dimensions")
    return pair
