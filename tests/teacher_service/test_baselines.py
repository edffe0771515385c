"""Random and Oracle (AGAIN appendix C, "Baselines")."""

import numpy as np
import pytest

from teacher_service.teachers import make_teacher


def test_random_is_uniform_in_the_box():
    teacher = make_teacher("random", [0, 0], [3, 6], seed=0)
    tasks = np.array([teacher.sample_task() for _ in range(5000)])
    assert np.all(tasks >= 0) and np.all(tasks <= [3, 6])
    assert np.allclose(tasks.mean(axis=0), [1.5, 3.0], atol=0.1)
    assert teacher.curriculum_state().random_ratio == 1.0


def test_oracle_starts_easy_and_steps_toward_hard():
    teacher = make_teacher("oracle", [0, 0], [3, 6], seed=0)
    state = teacher.curriculum_state()
    assert state.gaussians[0].mean == (0.0, 6.0)  # low stumps, wide spacing
    assert state.in_index == 0 and state.in_length == 50
    tasks = np.array([teacher.sample_task() for _ in range(2000)])
    assert tasks[:, 0].mean() < 0.15 and tasks[:, 1].mean() > 5.8
    for _ in range(49):
        teacher.update(teacher.sample_task(), 300.0)
    assert teacher.curriculum_state().in_index == 0  # window not full yet
    teacher.update(teacher.sample_task(), 300.0)
    assert teacher.curriculum_state().in_index == 1
    for _ in range(100):
        teacher.update(teacher.sample_task(), 100.0)  # below 230: stays
    assert teacher.curriculum_state().in_index == 1
    for _ in range(60 * 50):
        teacher.update(teacher.sample_task(), 300.0)
    state = teacher.curriculum_state()
    assert state.in_index == 49
    assert state.gaussians[0].mean == pytest.approx((3.0, 0.0))


def test_oracle_corners_are_required_beyond_two_dimensions():
    with pytest.raises(ValueError, match="easy_corner"):
        make_teacher("oracle", [0, 0, 0], [1, 1, 1], seed=0)
    teacher = make_teacher(
        "oracle", [0, 0, 0], [1, 1, 1], seed=0, easy_corner=[0, 0, 0], hard_corner=[1, 1, 1]
    )
    assert teacher.sample_task().shape == (3,)
