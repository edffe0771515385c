"""Every condition keeps its seeds: a teacher's seed slot is part of its registration
(teacher_service.teachers.register_teacher), so adding a teacher moves no one.

``data/seeds_of_every_condition.json`` holds the (teacher, learner) seeds of every run of
three presets (seeds 0 and 7), as the run graph gave them when the slots were still the
places of a list: every run made since then has exactly these seeds.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from orchestration.cli_run import load_preset
from orchestration.graph import build_run_graph
from orchestration.spec import SEED_ORDER, Condition, parse_condition
from teacher_service.teachers import RandomTeacher
from teacher_service.teachers.factory import (
    BASELINE,
    REGISTRATIONS,
    SECOND_RUN,
    TEACHERS,
    register_teacher,
)

PINNED = json.loads((Path(__file__).parent / "data" / "seeds_of_every_condition.json").read_text())


def _seeds(preset: str) -> dict[str, list[int]]:
    spec = dataclasses.replace(load_preset(preset), seeds=(0, 7))
    graph = build_run_graph(spec)
    return {run_id: [r.teacher_seed, r.learner_seed] for run_id, r in sorted(graph.runs.items())}


@pytest.mark.parametrize("preset", sorted(PINNED))
def test_every_condition_keeps_its_seeds(preset):
    assert _seeds(preset) == PINNED[preset]


class _NewBaseline(RandomTeacher):
    """A teacher registered after the others (as TeachMyAgent's set will be)."""

    name = "test-new-baseline"


@pytest.fixture
def new_baseline():
    registration = register_teacher(
        _NewBaseline, BASELINE, (1 + max(c.seed_slot for c in SEED_ORDER),)
    )
    yield registration
    del REGISTRATIONS[_NewBaseline.name], TEACHERS[_NewBaseline.name]


def test_a_new_teacher_takes_a_new_slot_and_moves_no_one(new_baseline):
    condition = parse_condition(new_baseline.name)
    assert condition == Condition(new_baseline.name) and not condition.is_second_run
    assert condition.seed_slot == new_baseline.seed_slots[0]  # the first free slot
    for preset in sorted(PINNED):
        assert _seeds(preset) == PINNED[preset]


def test_registrations_are_checked(new_baseline):
    class Again(RandomTeacher):
        name = "test-again"

    with pytest.raises(ValueError, match="registered already"):
        register_teacher(_NewBaseline, BASELINE, (40,))
    slot = new_baseline.seed_slots[0]
    taken = rf"taken: {slot} by 'test-new-baseline'.*next free slot is {slot + 1}"
    with pytest.raises(ValueError, match=taken):
        register_teacher(Again, BASELINE, (slot,))
    with pytest.raises(ValueError, match="owns 2 seed slot"):
        register_teacher(Again, SECOND_RUN, (40,))
    with pytest.raises(ValueError, match="takes a 'prior' argument"):
        register_teacher(Again, SECOND_RUN, (40, 41))
    with pytest.raises(ValueError, match="role 'teacher' is not one of"):
        register_teacher(Again, "teacher", (40,))
    assert "test-again" not in REGISTRATIONS
