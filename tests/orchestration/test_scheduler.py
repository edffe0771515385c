"""The scheduling policy, simulated: first runs first, no idle CPU, near the lower bound."""

from __future__ import annotations

import dataclasses

import pytest

from orchestration.cli_run import load_preset
from orchestration.graph import build_run_graph
from orchestration.scheduler import Scheduler, lower_bound, simulate
from orchestration.spec import spec_from_dict


def test_first_runs_and_long_runs_go_first():
    spec = spec_from_dict(
        {
            "name": "s",
            "student": "toy",
            "seeds": 2,
            "budget": 100,
            "conditions": ["alp-gmm", "again-r", "random"],
        }
    )
    scheduler = Scheduler(build_run_graph(spec))
    order = scheduler.take(3)
    assert order == ["alp-gmm.s00:first", "alp-gmm.s01:first", "random.s00:baseline"]
    assert "again-r.s00:second" not in scheduler.ready()
    scheduler.finish("alp-gmm.s00:first")
    ready = scheduler.ready()
    assert ready[0] == "random.s01:baseline"  # K left beats K/2
    assert set(ready[1:]) == {"alp-gmm.s00:rest", "again-r.s00:second"}


def test_a_failed_first_run_skips_its_second_runs_only():
    spec = spec_from_dict(
        {
            "name": "s",
            "student": "toy",
            "seeds": 2,
            "budget": 100,
            "conditions": ["alp-gmm", "in-t", "oracle"],
        }
    )
    scheduler = Scheduler(build_run_graph(spec))
    scheduler.take(10)
    skipped = scheduler.fail("alp-gmm.s00:first", "boom")
    assert set(skipped) == {"alp-gmm.s00:rest", "in-t.s00:second"}
    assert "in-t.s01:second" not in scheduler.failed


@pytest.mark.parametrize("slots", [2, 4, 7, 16])
def test_toy_paper_makespan_is_near_its_lower_bound(slots):
    graph = build_run_graph(load_preset("toy-paper"))
    durations = {k: float(s.cost) for k, s in graph.stages.items()}
    makespan = simulate(graph, durations, slots)
    assert makespan <= 1.05 * lower_bound(graph, durations, slots)


def test_with_few_seeds_the_critical_path_bounds_it():
    spec = dataclasses.replace(load_preset("toy-paper"), seeds=(0,))
    graph = build_run_graph(spec)
    durations = {k: float(s.cost) for k, s in graph.stages.items()}
    assert lower_bound(graph, durations, 64) == spec.budget
    assert simulate(graph, durations, 64) == spec.budget
