"""Which stage runs next: list scheduling by critical path, within a number of slots.

The policy is pure (no Ray, no clocks) so that it can be tested and simulated:

- a stage is *ready* when every stage it depends on is done;
- among ready stages, the one with the longest remaining path to the end of the graph
  (its *bottom level*: its own cost plus the longest chain of dependents) goes first.
  A first run (K/2, then a K/2 second run behind it) has bottom level K, like a
  baseline; ties go to first runs, because each one unblocks up to twelve second runs,
  then to the lower seed id;
- every free slot is filled at once (the driver asks for as many stages as it has free
  slots), so no CPU idles while anything is ready.

With many more stages than slots this is within a small factor of the lower bound
max(total work / slots, critical path); :func:`simulate` measures it.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Mapping

from orchestration.graph import FIRST, RunGraph

__all__ = ["Scheduler", "lower_bound", "simulate"]


class Scheduler:
    """The state of every stage: pending, running, done or failed (with its dependents)."""

    def __init__(
        self,
        graph: RunGraph,
        done: Iterable[str] = (),
        costs: Mapping[str, float] | None = None,
    ) -> None:
        self.graph = graph
        costs = dict(costs or {})
        self._cost = {k: float(costs.get(k, s.cost)) for k, s in graph.stages.items()}
        self._level = self._bottom_levels()
        self.done: set[str] = set(done) & set(graph.stages)
        self.running: set[str] = set()
        self.failed: dict[str, str] = {}
        """Stage key -> why (its own error, or the dependency that failed)."""

    def _bottom_levels(self) -> dict[str, float]:
        levels: dict[str, float] = {}
        dependents: dict[str, list[str]] = {k: [] for k in self.graph.stages}
        for stage in self.graph.stages.values():
            for dep in stage.depends_on:
                dependents[dep].append(stage.key)

        def level(key: str) -> float:
            if key not in levels:
                below = [level(d) for d in dependents[key]]
                levels[key] = self._cost[key] + max(below, default=0.0)
            return levels[key]

        for key in self.graph.stages:
            level(key)
        return levels

    def priority(self, key: str) -> tuple[float, int, int, str]:
        """Smaller goes first."""
        stage = self.graph.stages[key]
        seed = self.graph.runs[stage.run_id].seed_id
        return (-self._level[key], 0 if stage.kind == FIRST else 1, seed, key)

    @property
    def pending(self) -> list[str]:
        taken = self.done | self.running | set(self.failed)
        return [k for k in self.graph.stages if k not in taken]

    def ready(self) -> list[str]:
        """Pending stages whose dependencies are done, best first."""
        ready = [
            k for k in self.pending if all(d in self.done for d in self.graph.stages[k].depends_on)
        ]
        return sorted(ready, key=self.priority)

    def take(self, slots: int) -> list[str]:
        """Mark up to ``slots`` ready stages running and return them."""
        chosen = self.ready()[: max(0, slots)]
        self.running.update(chosen)
        return chosen

    def finish(self, key: str) -> None:
        self.running.discard(key)
        self.done.add(key)

    def fail(self, key: str, why: str) -> list[str]:
        """Mark ``key`` failed and every stage that (transitively) needs it; return those."""
        self.running.discard(key)
        self.failed[key] = why
        skipped = []
        frontier = [key]
        while frontier:
            current = frontier.pop()
            for stage in self.graph.stages.values():
                if current in stage.depends_on and stage.key not in self.failed:
                    self.failed[stage.key] = f"needs {key}, which failed"
                    skipped.append(stage.key)
                    frontier.append(stage.key)
        return skipped

    @property
    def finished(self) -> bool:
        return not self.running and not self.pending


def lower_bound(graph: RunGraph, durations: Mapping[str, float], slots: int) -> float:
    """max(total work / slots, longest dependency chain), with measured durations."""
    total = sum(durations[k] for k in graph.stages)
    chain: dict[str, float] = {}

    def finish_time(key: str) -> float:
        if key not in chain:
            deps = graph.stages[key].depends_on
            chain[key] = durations[key] + max((finish_time(d) for d in deps), default=0.0)
        return chain[key]

    critical = max((finish_time(k) for k in graph.stages), default=0.0)
    return max(total / max(1, slots), critical)


def simulate(
    graph: RunGraph,
    durations: Mapping[str, float],
    slots: int,
    costs: Mapping[str, float] | None = None,
) -> float:
    """Makespan of the policy on ``slots`` identical slots, with known stage durations."""
    scheduler = Scheduler(graph, costs=costs)
    now = 0.0
    events: list[tuple[float, str]] = []
    free = slots
    while not scheduler.finished:
        for key in scheduler.take(free):
            heapq.heappush(events, (now + durations[key], key))
            free -= 1
        if not events:
            raise RuntimeError("scheduler stalled: a stage is never ready")
        now, key = heapq.heappop(events)
        scheduler.finish(key)
        free += 1
    return now
