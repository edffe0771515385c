"""ADR (TeachMyAgent's ``teachers/algos/adr.py``): a point that grows at its boundaries."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from teacher_service.teachers import make_teacher, teacher_hyperparameters
from teacher_service.teachers.adr import ADRTeacher
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS
from tests.teacher_service.teachmyagent_helpers import (
    check_service_restart,
    check_state_round_trip,
    drive,
    toy,
)

# Thresholds the toy's [0, 1] returns reach (the benchmark's 180 / 0 are Stump Tracks').
TOY: dict[str, Any] = {
    "max_reward_threshold": 0.6,
    "min_reward_threshold": 0.0,
    "initial_point": [0.0, 0.0],
}


def adr(seed: int = 1, **kwargs: Any) -> ADRTeacher:
    teacher = make_teacher("adr", LOW, HIGH, seed, TOY_REWARDS, **kwargs)
    assert isinstance(teacher, ADRTeacher)
    return teacher


def test_defaults_are_the_benchmarks():
    assert teacher_hyperparameters("adr") == {
        "step_size": 0.1,
        "max_reward_threshold": 180.0,
        "min_reward_threshold": 0.0,
        "boundary_sampling_p": 0.7,
        "queue_len": 10,
        "initial_point": None,
        "scale_reward": False,
    }


def test_it_starts_on_stump_tracks_easy_task_and_stays_there_until_a_queue_decides():
    teacher = adr(queue_len=3, max_reward_threshold=0.5)
    # (0, 1) in the unit box: stump height 0, the widest spacing.
    for _ in range(2):
        task = teacher.sample_task()
        np.testing.assert_array_equal(task, [0.0, 6.0])
        teacher.update(task, 1.0)
    assert teacher.moves == 0
    teacher.update(teacher.sample_task(), 1.0)  # every queue is full, mean 1 >= 0.5
    # Each boundary moved out by 0.1 (as a float32), except where the box stops it.
    np.testing.assert_array_equal(teacher.cur_low, [0.0, float(np.float32(5.9))])
    np.testing.assert_array_equal(teacher.cur_high, [float(np.float32(0.1)), 6.0])
    assert teacher.moves == 1 and teacher.curriculum_state().in_index == 1
    assert all(not q for q in teacher.min_queues + teacher.max_queues)


def test_a_low_mean_moves_a_boundary_inward_but_not_past_the_other():
    teacher = adr(
        queue_len=2,
        step_size=0.25,
        max_reward_threshold=0.5,
        min_reward_threshold=0.1,
        initial_point=[0.5, 0.5],
    )
    for _ in range(2):
        teacher.update(teacher.sample_task(), 1.0)  # grows to [1.25, 1.75] x [2.75, 3.25]
    np.testing.assert_array_equal(teacher.cur_low, [1.25, 2.75])
    for _ in range(2):  # height on its upper boundary, spacing inside: one queue fills
        teacher.update(np.array([1.75, 3.0]), 0.0)
    assert (teacher.cur_low[0], teacher.cur_high[0]) == (1.25, 1.5)
    for _ in range(2):  # and on its lower one: up by 0.25, onto the upper boundary
        teacher.update(np.array([1.25, 3.0]), 0.0)
    assert teacher.cur_low[0] == teacher.cur_high[0] == 1.5
    for _ in range(2):  # on both now: neither may pass the other
        teacher.update(np.array([1.5, 3.0]), 0.0)
    assert teacher.cur_low[0] == teacher.cur_high[0] == 1.5
    for _ in range(2):  # a middling mean (between the thresholds) moves nothing
        teacher.update(np.array([1.5, 2.75]), 0.3)
    assert teacher.cur_low[1] == 2.75 and teacher.moves == 3
    assert teacher.min_queues[1] == [] and teacher.max_queues[0] == []


def test_boundaries_are_float32_numbers_as_the_references():
    teacher = adr(queue_len=1, max_reward_threshold=0.5, initial_point=[0.0, 0.0])
    for _ in range(6):  # the upper height boundary goes up by 0.1 six times
        teacher.update(np.array([teacher.cur_high[0], 0.0]), 1.0)
    expected = np.float32(0.0)
    for _ in range(6):
        expected = np.float32(float(expected) + 0.1)
    assert teacher.cur_high[0] == float(expected) == 0.6000000238418579


def test_thresholds_compare_raw_returns_unless_scale_reward():
    def moved(scale: bool) -> bool:
        teacher = adr(
            queue_len=3,
            max_reward_threshold=0.8,
            min_reward_threshold=-1.0,
            scale_reward=scale,
            initial_point=[0.5, 0.5],
        )
        for reward in (3.0, 0.0, 0.0):  # raw mean 1.0; mapped onto [0, 1]: 1/3
            teacher.update(teacher.sample_task(), reward)
        return teacher.moves == 1

    assert moved(scale=False) and not moved(scale=True)
    teacher = adr(scale_reward=True, max_reward_threshold=0.8, min_reward_threshold=-1.0)
    assert teacher.thresholds == (0.0, 0.8)  # mapped (and clipped) by the reward range


def test_boundary_sampling_picks_either_boundary_unless_both_are_on_the_box():
    teacher = adr(boundary_sampling_p=1.0)
    teacher.cur_low = np.array([0.0, 1.0])  # height: lower boundary on the box
    teacher.cur_high = np.array([1.0, 6.0])  # spacing: upper boundary on the box
    tasks = np.array([teacher.sample_task() for _ in range(4000)])
    for i in range(2):
        # dimension i is chosen half the time, then either boundary half the time.
        assert np.mean(tasks[:, i] == teacher.cur_low[i]) == pytest.approx(0.25, abs=0.03)
        assert np.mean(tasks[:, i] == teacher.cur_high[i]) == pytest.approx(0.25, abs=0.03)
    teacher.cur_low, teacher.cur_high = np.array(LOW), np.array(HIGH)  # the whole box
    tasks = np.array([teacher.sample_task() for _ in range(500)])
    assert not np.any((tasks == LOW) | (tasks == HIGH))  # no boundary sampling left
    assert teacher.curriculum_state().random_ratio == 1.0


def test_the_uniform_stream_restarts_at_every_move():
    """The reference re-seeds its gym Box whenever a boundary moves."""
    teacher = adr(queue_len=1, boundary_sampling_p=0.0, max_reward_threshold=0.5)
    teacher.update(teacher.sample_task(), 1.0)  # grows to a 0.1 x 0.1 box
    unit = []
    for _ in range(2):
        low, high = teacher.cur_low.copy(), teacher.cur_high.copy()
        unit.append([(teacher.sample_task() - low) / (high - low) for _ in range(3)])
        teacher.update(np.array([high[0], (low[1] + high[1]) / 2]), 1.0)  # height grows
        assert not np.array_equal(teacher.cur_high, high)
    np.testing.assert_allclose(unit[0], unit[1], rtol=1e-12)


def test_default_initial_point_beyond_two_dimensions_is_drawn_from_the_seed():
    a, b, c = (make_teacher("adr", [0, 0, 0], [1, 2, 3], seed) for seed in (4, 4, 5))
    assert isinstance(a, ADRTeacher) and isinstance(c, ADRTeacher)
    np.testing.assert_array_equal(a.sample_task(), b.sample_task())
    assert not np.array_equal(a.cur_low, c.cur_low)
    assert np.all((a.cur_low >= 0) & (a.cur_low <= [1, 2, 3]))
    assert a.hyperparameters()["initial_point"] is None


def test_it_learns_the_toy_and_is_deterministic():
    runs = [drive(adr(seed=3, **TOY), toy(), 3000) for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])
    other = drive(adr(seed=4, **TOY), toy(), 3000)
    assert not np.array_equal(runs[0], other)
    teacher, student = adr(seed=3, **TOY), toy()
    drive(teacher, student, 3000)
    assert teacher.moves > 10 and student.score() > 5
    assert np.all(teacher.cur_high - teacher.cur_low > 0.5)


def test_state_round_trip_mid_run_continues_exactly():
    teacher = check_state_round_trip("adr", {**TOY, "queue_len": 5}, split=1234, rest=800)
    assert teacher.moves > 0


@pytest.mark.parametrize(
    ("hyperparameters", "expected"),
    [
        ({"step_size": 0.0}, r"step_size must be a finite number in \(0, inf\)"),
        ({"step_size": "0.1"}, "step_size must be a finite number"),
        ({"boundary_sampling_p": 1.5}, r"boundary_sampling_p must be a probability in \[0, 1\]"),
        ({"queue_len": 0}, r"queue_len must be an integer in \[1, "),
        ({"initial_point": [2.0, 0.0]}, "initial_point must be a list of numbers in"),
        ({"initial_point": [0.5]}, "one per task dimension"),
        ({"max_reward_threshold": float("nan")}, "max_reward_threshold must be a finite"),
        ({"min_reward_threshold": 1.0, "max_reward_threshold": 0.5}, "must not exceed"),
        ({"scale_reward": "yes"}, "scale_reward must be true or false"),
    ],
)
def test_bad_hyperparameters_are_refused(hyperparameters: dict[str, Any], expected: str):
    with pytest.raises(ValueError, match=expected):
        adr(**hyperparameters)


def test_a_state_that_is_not_adrs_is_refused_and_changes_nothing():
    teacher = adr(**TOY)
    drive(teacher, toy(), 50)
    state = teacher.state_dict()
    broken = {**state, "teacher": {**state["teacher"], "cur_high": np.array([9.0, 9.0])}}
    with pytest.raises(ValueError, match="not inside the task box"):
        teacher.load_state_dict(broken)
    assert teacher.state_dict()["teacher"]["cur_high"].tolist() == (
        state["teacher"]["cur_high"].tolist()
    )


def test_through_a_real_service_that_restarts(tmp_path):
    hyperparameters = {**TOY, "queue_len": 5, "max_reward_threshold": 0.03}
    check_service_restart(tmp_path, "adr", hyperparameters, before=250, after=100)
