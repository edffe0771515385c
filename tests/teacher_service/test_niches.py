"""IN-P / IN-T / IN-R (AGAIN appendix B, Algorithms 2-4)."""

import copy

import numpy as np
import pytest

from student_worker.toy import ToyStudent
from teacher_service.teachers import Prior, make_teacher
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, drive, handmade_prior


def test_delta_lp_filter_builds_c_and_r(prior):
    parsed = prior
    niches = parsed.niches(0.1)
    expected_c = [g for g in parsed.gmms if np.any(g.mixture.alp > 0.1)]
    assert len(niches) == len(expected_c) > 0
    for kept, raw in zip(niches.gmms, expected_c, strict=True):
        assert np.all(kept.alp > 0.1)
        assert kept.size == int(np.sum(raw.mixture.alp > 0.1))
        assert set(kept.sources) == {"in"}
    assert list(niches.thresholds) == [g.reward_mean for g in expected_c]
    # A stricter threshold keeps fewer Gaussians.
    assert sum(g.size for g in parsed.niches(0.5).gmms) < sum(g.size for g in niches.gmms)


def test_in_p_pools_every_niche(prior):
    teacher = make_teacher("in-p", LOW, HIGH, 2, TOY_REWARDS, prior=prior)
    niches = prior.niches(0.1)
    state = teacher.curriculum_state()
    assert len(state.gaussians) == sum(g.size for g in niches.gmms)
    assert state.random_ratio == 0.0 and state.fit_count == 0
    drive(teacher, ToyStudent(LOW, HIGH, seed=3), 600)
    assert teacher.curriculum_state().in_index == 0


def test_in_t_steps_through_c_every_update_rate(prior):
    teacher = make_teacher("in-t", LOW, HIGH, 2, TOY_REWARDS, prior=prior, update_rate=100)
    length = teacher.curriculum_state().in_length
    assert length is not None and length >= 3
    for expected in range(length + 2):
        assert teacher.curriculum_state().in_index == min(expected, length - 1)
        drive(teacher, ToyStudent(LOW, HIGH, seed=3), 100)


def test_in_r_advances_when_window_mean_exceeds_threshold(prior):
    teacher = make_teacher("in-r", LOW, HIGH, 2, TOY_REWARDS, prior=prior, reward_window=10)
    threshold = prior.niches(0.1).thresholds[0]
    below = threshold - 0.05
    for _ in range(30):  # the window fills but its mean stays below R[0]
        teacher.update(teacher.sample_task(), below)
    assert teacher.curriculum_state().in_index == 0
    assert teacher.curriculum_state().extra["window_size"] == 10
    # Each return of 1.0 replaces a low one; the first k whose window mean exceeds R[0]:
    k = next(k for k in range(1, 11) if (k + (10 - k) * below) / 10 > threshold)
    for _ in range(k - 1):
        teacher.update(teacher.sample_task(), 1.0)
    assert teacher.curriculum_state().in_index == 0
    teacher.update(teacher.sample_task(), 1.0)
    state = teacher.curriculum_state()
    assert state.in_index == 1
    assert state.extra["window_size"] == 0  # cleared on advance
    assert state.extra["threshold"] == prior.niches(0.1).thresholds[1]


def test_in_r_window_of_10_advances_only_strictly_above_the_threshold():
    """The reference scripts pass a window of 10 returns (run.py --r_list_len) and EGT
    advances on ``mean > R[i]``: 10 returns equal to R[0] do not advance, an 11th above
    it does."""
    teacher = make_teacher("in-r", LOW, HIGH, 2, TOY_REWARDS, prior=handmade_prior([0.5] * 3))
    for _ in range(10):
        teacher.update(teacher.sample_task(), 0.5)
    state = teacher.curriculum_state()
    assert state.in_index == 0 and state.extra["window_size"] == 10  # full, mean == 0.5
    teacher.update(teacher.sample_task(), 0.6)  # (9 x 0.5 + 0.6) / 10 = 0.51 > 0.5
    assert teacher.curriculum_state().in_index == 1
    assert teacher.curriculum_state().extra["window_size"] == 0


def test_in_r_advance_on_tie_keeps_the_earlier_rule():
    teacher = make_teacher(
        "in-r", LOW, HIGH, 2, TOY_REWARDS, prior=handmade_prior([0.5] * 3), advance_on_tie=True
    )
    for _ in range(10):
        teacher.update(teacher.sample_task(), 0.5)
    assert teacher.curriculum_state().in_index == 1


def test_in_r_states_saved_before_advance_on_tie_load_with_ties_advancing():
    """An IN-R state of an earlier release has no ``advance_on_tie``: it advanced on
    ``>=``, so it loads into a teacher built that way and continues exactly, and a
    teacher with today's ``>`` refuses it instead of changing its course."""
    prior = handmade_prior([0.5] * 4)
    old = {"reward_window": 50, "advance_on_tie": True}
    original = make_teacher("in-r", LOW, HIGH, 2, TOY_REWARDS, prior=prior, **old)
    for _ in range(30):
        original.update(original.sample_task(), 0.5)
    state = original.state_dict()
    del state["hyperparameters"]["advance_on_tie"]
    restored = make_teacher("in-r", LOW, HIGH, 2, TOY_REWARDS, prior=prior, **old)
    restored.load_state_dict(state)
    for _ in range(40):  # the window fills at 50 with a mean of exactly 0.5: both advance
        task = original.sample_task()
        assert np.array_equal(restored.sample_task(), task)
        original.update(task, 0.5)
        restored.update(task, 0.5)
    assert restored.curriculum_state().in_index == original.curriculum_state().in_index == 1
    strict = make_teacher("in-r", LOW, HIGH, 2, TOY_REWARDS, prior=prior, reward_window=50)
    with pytest.raises(ValueError, match="hyperparameters"):
        strict.load_state_dict(state)


def test_in_teachers_need_a_compatible_prior(prior):
    for name in ("in-p", "in-t", "in-r", "again-p", "again-t", "again-r"):
        with pytest.raises(ValueError, match="needs a prior"):
            make_teacher(name, LOW, HIGH, 1, TOY_REWARDS)
        with pytest.raises(ValueError, match="another task space"):
            make_teacher(name, [0, 0], [3, 5], 1, TOY_REWARDS, prior=prior)
        with pytest.raises(ValueError, match="another task space"):
            make_teacher(name, [0, 0, 0], [3, 6, 1], 1, TOY_REWARDS, prior=prior)
        with pytest.raises(ValueError, match="reward_range"):
            make_teacher(name, LOW, HIGH, 1, (-150, 350), prior=prior)


def test_malformed_priors_are_named(prior):
    # A prior's JSON form is parsed once, by Prior.from_dict; teachers take only a Prior.
    data = prior.to_dict()
    broken = copy.deepcopy(data)
    del broken["gmms"][0]["means"]
    with pytest.raises(ValueError, match="missing the field 'means'"):
        Prior.from_dict(broken)
    with pytest.raises(ValueError, match="version"):
        Prior.from_dict({**data, "version": 99})
    wrong_dim = copy.deepcopy(data)
    wrong_dim["gmms"][0]["means"] = [[0.0, 0.0, 0.0, 0.0]] * len(wrong_dim["gmms"][0]["weights"])
    with pytest.raises(ValueError, match="shape"):
        Prior.from_dict(wrong_dim)
    with pytest.raises(ValueError, match="must be a dict"):
        Prior.from_dict("prior.json")
    for not_a_prior in ("prior.json", data):
        with pytest.raises(ValueError, match="takes its prior as a Prior"):
            make_teacher("in-p", LOW, HIGH, 1, TOY_REWARDS, prior=not_a_prior)


def test_empty_expert_curriculum_falls_back_to_uniform(prior):
    teacher = make_teacher("in-r", LOW, HIGH, 1, TOY_REWARDS, prior=prior, delta_lp=1.0)
    state = teacher.curriculum_state()
    assert state.in_length == 0 and state.gaussians == () and state.random_ratio == 1.0
    tasks = np.array([teacher.sample_task() for _ in range(2000)])
    assert np.allclose(tasks.mean(axis=0), [1.5, 3.0], atol=0.15)
    teacher.update(tasks[0], 0.5)
