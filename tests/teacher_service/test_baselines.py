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


# -- the reference Oracle (flowersteam/meta-acl oracle_teacher.py, GaussianOracleTeacher) --


def oracle_at(step: int, **kwargs):
    """An Oracle on Stump Tracks' box moved ``step`` positions by returns of 300."""
    teacher = make_teacher("oracle", [0, 0], [3, 6], seed=1, **kwargs)
    for _ in range(step * 50):
        teacher.update(teacher.sample_task(), 300.0)
    assert teacher.curriculum_state().in_index == step
    return teacher


def test_oracle_covariance_is_diag_005_in_task_units():
    """The reference passes std=0.05 as the covariance's diagonal, in raw task units:
    a standard deviation of about 0.224 on both height and spacing (not 0.05 x width)."""
    teacher = oracle_at(25)
    view = teacher.curriculum_state().gaussians[0]
    assert view.covariance == ((0.05, 0.0), (0.0, 0.05))
    assert view.mean == pytest.approx((3.0 * 25 / 49, 6.0 - 6.0 * 25 / 49))
    tasks = np.array([teacher.sample_task() for _ in range(20_000)])
    assert np.allclose(tasks.std(axis=0), np.sqrt(0.05), rtol=0.03)
    assert np.allclose(tasks.mean(axis=0), view.mean, atol=0.01)


def test_oracle_walks_50_means_from_easy_to_hard_both_included():
    teacher = make_teacher("oracle", [0, 0], [3, 6], seed=1)
    means = []
    for _ in range(60):
        means.append(teacher.curriculum_state().gaussians[0].mean)
        for _ in range(50):
            teacher.update(teacher.sample_task(), 300.0)
    expected = np.column_stack([np.linspace(0, 3, 50), np.linspace(6, 0, 50)])
    assert np.allclose(means[:50], expected)
    assert np.allclose(means[50:], expected[-1])  # stays on the hardest mean
    assert teacher.curriculum_state().in_length == 50


def test_oracle_moves_on_a_mean_of_exactly_230_and_its_window_slides():
    teacher = make_teacher("oracle", [0, 0], [3, 6], seed=1)
    for _ in range(50):
        teacher.update(teacher.sample_task(), 230.0)  # mean == 230: ">=" moves
    assert teacher.curriculum_state().in_index == 1
    assert len(teacher.window) == 0  # cleared on the move
    for _ in range(50):
        teacher.update(teacher.sample_task(), 100.0)  # full, below: nothing is cleared
    # Each 300 pushes out a 100: the mean reaches 230 with the 33rd (17 x 100 + 33 x 300).
    for _ in range(32):
        teacher.update(teacher.sample_task(), 300.0)
    assert teacher.curriculum_state().in_index == 1
    teacher.update(teacher.sample_task(), 300.0)
    assert teacher.curriculum_state().in_index == 2


def test_oracle_clears_its_window_on_the_last_mean_too():
    teacher = oracle_at(49)
    for _ in range(49):
        teacher.update(teacher.sample_task(), 300.0)
    assert len(teacher.window) == 49
    teacher.update(teacher.sample_task(), 300.0)
    assert teacher.curriculum_state().in_index == 49
    assert len(teacher.window) == 0


def test_oracle_thresholds_raw_returns():
    """The reference feeds the Oracle raw returns (not the [0, 1] normalised ones): on the
    toy student, whose returns are competences, the threshold is the mastery level."""
    teacher = make_teacher("oracle", [0, 0], [3, 6], seed=1, reward_range=(0, 1))
    for _ in range(50):
        teacher.update(teacher.sample_task(), 0.74)
    assert teacher.curriculum_state().in_index == 0  # 0.74 < 230, also normalised
    teacher = make_teacher(
        "oracle", [0, 0], [3, 6], seed=1, reward_range=(0, 1), reward_threshold=0.75
    )
    for _ in range(50):
        teacher.update(teacher.sample_task(), 0.75)
    assert teacher.curriculum_state().in_index == 1


def test_oracle_std_keeps_the_earlier_unit_box_geometry_bit_for_bit():
    """Students stored before the reference check are pinned to std=0.05 (unit box),
    n_steps=50 and ">": they draw exactly the tasks that release drew."""
    teacher = make_teacher(
        "oracle", [0, 0], [3, 6], seed=5, std=0.05, n_steps=50, advance_on_tie=False
    )
    rng = np.random.default_rng(np.random.SeedSequence(5))
    low, width = np.array([0.0, 0.0]), np.array([3.0, 6.0])
    for reward, index_after in ((230.0, 0), (231.0, 1), (231.0, 2)):  # ">": 230 stays
        for _ in range(50):
            index = teacher.curriculum_state().in_index
            unit_mean = np.array([0.0, 1.0]) + (index / 50) * np.array([1.0, -1.0])
            unit = np.clip(unit_mean + 0.05 * rng.standard_normal(2), 0.0, 1.0)
            task = teacher.sample_task()
            assert np.array_equal(task, low + unit * width)
            teacher.update(task, reward)
        assert teacher.curriculum_state().in_index == index_after
    view = teacher.curriculum_state().gaussians[0]
    assert np.allclose(view.covariance, [[0.15**2, 0.0], [0.0, 0.30**2]])
    assert teacher.curriculum_state().in_length == 51
