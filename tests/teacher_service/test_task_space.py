import math

import numpy as np
import pytest

from teacher_service.teachers.task_space import RewardRange, TaskSpace


def test_box_validation_names_the_problem():
    with pytest.raises(ValueError, match=r"dimension 1 has low=6.0 >= high=6.0"):
        TaskSpace.from_bounds([0, 6], [3, 6])
    with pytest.raises(ValueError, match="2 dimensions but high has 1"):
        TaskSpace.from_bounds([0, 0], [1])
    with pytest.raises(ValueError, match="finite"):
        TaskSpace.from_bounds([0, -math.inf], [1, 1])
    with pytest.raises(ValueError, match="at least one dimension"):
        TaskSpace.from_bounds([], [])


def test_task_validation():
    space = TaskSpace.from_bounds([0, 0], [3, 6])
    assert space.validate_task([1.5, 2]).tolist() == [1.5, 2.0]
    with pytest.raises(ValueError, match=r"2 dimensions .*got shape \(3,\)"):
        space.validate_task([1, 2, 3])
    with pytest.raises(ValueError, match="finite"):
        space.validate_task([np.nan, 1])
    with pytest.raises(ValueError, match="outside the task space"):
        space.validate_task([3.5, 1])
    with pytest.raises(ValueError, match="vector of 2 numbers"):
        space.validate_task(["a", 1])
    # float round-off just past the edge is accepted and clipped
    assert space.validate_task([3 + 1e-12, 0])[0] == 3.0


def test_reward_normalisation_clips_to_unit_interval():
    rewards = RewardRange.from_pair((-150, 350))
    assert rewards.normalise(-150) == 0.0
    assert rewards.normalise(100) == 0.5
    assert rewards.normalise(1e6) == 1.0
    assert rewards.normalise(-1e6) == 0.0
    for bad in (math.nan, math.inf, "3", None, True):
        with pytest.raises(ValueError, match="reward must be"):
            rewards.validate(bad)
    with pytest.raises(ValueError, match="low < high"):
        RewardRange.from_pair((1, 1))
