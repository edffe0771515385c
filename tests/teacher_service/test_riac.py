"""RIAC (TeachMyAgent's ``teachers/algos/riac.py``): a tree of regions split where
learning progress differs."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from teacher_service.teachers import make_teacher, teacher_hyperparameters
from teacher_service.teachers.riac import RIACTeacher
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS
from tests.teacher_service.teachmyagent_helpers import (
    check_service_restart,
    check_state_round_trip,
    drive,
    toy,
)

WIDTH = np.array(HIGH) - np.array(LOW)


def riac(seed: int = 1, **kwargs: Any) -> RIACTeacher:
    teacher = make_teacher("riac", LOW, HIGH, seed, TOY_REWARDS, **kwargs)
    assert isinstance(teacher, RIACTeacher)
    return teacher


def test_defaults_are_the_benchmarks():
    assert teacher_hyperparameters("riac") == {
        "max_region_size": 150,
        "alp_window_size": None,
        "nb_split_attempts": 75,
        "min_region_size": None,
        "min_dims_range_ratio": 0.1,
        "discard_ratio": 0.25,
        "scale_reward": False,
    }


def test_region_alp_is_the_references_half_window_difference():
    teacher = riac(alp_window_size=4)
    assert teacher.region_alp([0.3, 0.9]) == 0.0  # two returns or fewer
    assert teacher.region_alp([0.0, 0.0, 1.0, 1.0]) == 1.0
    # Odd windows: the older part is the larger ([-3:-1] and [-1:] for 3 returns).
    assert teacher.region_alp([0.0, 1.0, 2.0]) == pytest.approx(1.5)
    # Only the last alp_window_size returns count.
    assert teacher.region_alp([9.0, 9.0, 0.0, 0.0, 1.0, 1.0]) == 1.0


def test_a_full_leaf_splits_into_two_wide_enough_and_populated_halves():
    teacher = riac(max_region_size=40, min_region_size=5, min_dims_range_ratio=0.2)
    rng = np.random.default_rng(0)
    for _ in range(40):
        teacher.update(teacher.space.uniform(rng), float(rng.random()))
    assert len(teacher.regions) == 1  # 40 pairs: not more than the maximum yet
    teacher.update(teacher.space.uniform(rng), 0.5)
    root, first, second = teacher.regions
    assert root.children == [1, 2] and teacher.splits == 1
    assert len(root.rewards) == 41  # the parent keeps its pairs
    assert len(first.rewards) + len(second.rewards) == 41
    assert len(first.rewards) >= 5 and len(second.rewards) >= 5
    for child in (first, second):
        assert np.all(child.high - child.low >= 0.2 * WIDTH - 1e-12)
        assert all(child.contains(task.tolist()) for task in child.tasks)
    # The halves tile the parent along one dimension.
    cut = np.flatnonzero(first.high != second.high)
    assert cut.size == 1 and first.high[cut] == second.low[cut]


def test_over_a_run_every_region_respects_the_size_rules():
    teacher = riac(max_region_size=30, min_dims_range_ratio=0.15)
    drive(teacher, toy(), 4000)
    assert teacher.splits > 5
    for region in teacher.regions:
        assert np.all(region.high - region.low >= 0.15 * WIDTH - 1e-12)
        assert len(region.children) in (0, 2)
        if not region.children:  # a leaf never holds more than max + 1 pairs
            assert len(region.rewards) <= 31
        elif region.capacity is not None:
            assert len(region.rewards) <= 31


def test_a_leaf_that_cannot_split_drops_its_oldest_pairs():
    # No cut can leave both halves 0.6 of the box wide: every split fails.
    teacher = riac(max_region_size=40, min_dims_range_ratio=0.6)
    rng = np.random.default_rng(1)
    rewards = rng.random(41)
    for reward in rewards:
        teacher.update(teacher.space.uniform(rng), float(reward))
    (root,) = teacher.regions
    assert teacher.splits == 0 and root.capacity is None
    np.testing.assert_array_equal(root.rewards, rewards[10:])  # int(40 / 4) dropped
    for _ in range(9):
        teacher.update(teacher.space.uniform(rng), 0.5)
    assert len(root.rewards) == 40  # unbounded now, as the reference's deque
    teacher.update(teacher.space.uniform(rng), 0.25)  # 41 again: another failed split
    assert len(root.rewards) == 31 and root.rewards[-1] == 0.25 and teacher.splits == 0


def test_the_split_separates_where_progress_differs():
    """The best of the attempts is the cut with the largest ALP difference."""
    teacher = riac(max_region_size=200, nb_split_attempts=75, min_region_size=20)
    rng = np.random.default_rng(2)
    for i in range(201):
        task = teacher.space.uniform(rng)
        # Low heights improve over time; high heights stay at 0.
        teacher.update(task, i / 200 if task[0] < 1.5 else 0.0)
    _, first, second = teacher.regions
    assert first.high[0] == second.low[0]  # cut across the height
    assert 1.2 < first.high[0] < 1.8  # near 1.5, where progress stops
    alps = [teacher.region_alp(region.rewards) for region in (first, second)]
    assert alps[0] > 0.2 > alps[1] * 4


def test_new_regions_start_with_the_last_attempts_alp():
    """The reference gives the children the ALPs of its last cut, not of the kept one."""

    def split_teacher(attempts: int) -> RIACTeacher:
        teacher = riac(max_region_size=200, nb_split_attempts=attempts, min_region_size=20)
        rng = np.random.default_rng(2)
        for i in range(201):
            task = teacher.space.uniform(rng)
            teacher.update(task, i / 200 if task[0] < 1.5 else 0.0)
        return teacher

    one = split_teacher(1)  # the last cut is the kept one
    assert [r.alp for r in one.regions[1:]] == [one.region_alp(r.rewards) for r in one.regions[1:]]
    many = split_teacher(75)
    kept = [many.region_alp(r.rewards) for r in many.regions[1:]]
    assert [r.alp for r in many.regions[1:]] != kept
    drive(many, toy(), 30)  # each child recomputes its ALP once a task falls in it
    assert all(r.alp == many.region_alp(r.rewards) for r in many.regions)


def test_sampling_favours_regions_of_progress():
    teacher = riac(max_region_size=60, min_region_size=10)
    rng = np.random.default_rng(3)
    for i in range(2000):
        task = teacher.sample_task()
        progress = (i % 200) / 200  # a saw tooth: keeps ALP high where it applies
        teacher.update(task, progress if task[0] < 1.0 else float(rng.random() < 0.0))
    tasks = np.array([teacher.sample_task() for _ in range(3000)])
    assert np.mean(tasks[:, 0] < 1.0) > 0.6  # a third of the box, most of the tasks
    assert teacher.curriculum_state().random_ratio == pytest.approx(0.2)


def test_it_learns_the_toy_and_is_deterministic():
    runs = [drive(riac(seed=3), toy(), 2000) for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], drive(riac(seed=4), toy(), 2000))
    teacher, student = riac(seed=3), toy()
    drive(teacher, student, 3000)
    assert teacher.splits > 3 and student.score() > 3


def test_state_round_trip_mid_run_continues_exactly():
    teacher = check_state_round_trip("riac", {"max_region_size": 40}, split=900, rest=600)
    assert teacher.splits > 5


@pytest.mark.parametrize(
    ("hyperparameters", "expected"),
    [
        ({"max_region_size": 1}, r"max_region_size must be an integer in \[2, 10,000\]"),
        ({"nb_split_attempts": 0}, "nb_split_attempts must be an integer"),
        ({"alp_window_size": 1}, "alp_window_size must be an integer"),
        ({"min_region_size": 100}, "leave both halves"),
        ({"min_dims_range_ratio": 1.5}, r"min_dims_range_ratio must be a fraction in \[0, 1\]"),
        ({"discard_ratio": 0.0}, r"discard_ratio must be a fraction in \(0, 1\]"),
        ({"discard_ratio": 0.001}, "drop at least one"),
        ({"scale_reward": None}, "scale_reward must be true or false"),
    ],
)
def test_bad_hyperparameters_are_refused(hyperparameters: dict[str, Any], expected: str):
    with pytest.raises(ValueError, match=expected):
        riac(**hyperparameters)


def test_a_state_that_is_not_a_tree_is_refused_and_changes_nothing():
    teacher = riac(max_region_size=30)
    drive(teacher, toy(), 200)
    state = teacher.state_dict()
    regions = [dict(r) for r in state["teacher"]["regions"]]
    regions[1]["parent"] = 5
    broken = {**state, "teacher": {**state["teacher"], "regions": regions}}
    with pytest.raises(ValueError, match="not a tree in order"):
        teacher.load_state_dict(broken)
    assert len(teacher.regions) == len(state["teacher"]["regions"])


def test_through_a_real_service_that_restarts(tmp_path):
    check_service_restart(tmp_path, "riac", {"max_region_size": 40}, before=300, after=100)
