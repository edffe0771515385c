"""AGAIN-P / T / R: IN mixed with a low-exploration ALP-GMM (AGAIN appendix B, Alg. 5)."""

import numpy as np
import pytest

from student_worker.toy import ToyStudent
from teacher_service.teachers import AGAINTeacher, decode_state, encode_state, make_teacher
from teacher_service.teachers.factory import BEFORE_REFERENCE_CHECK
from tests.teacher_service.conftest import (
    HIGH,
    LOW,
    TOY_REWARDS,
    drive,
    handmade_prior,
    same_state,
)


def new_again(name, prior, **kwargs) -> AGAINTeacher:
    teacher = make_teacher(name, LOW, HIGH, 4, TOY_REWARDS, prior=prior, **kwargs)
    assert isinstance(teacher, AGAINTeacher)
    return teacher


def test_only_in_gaussians_before_the_live_fit_then_the_union(prior):
    teacher = new_again("again-p", prior)
    state = teacher.curriculum_state()
    assert {g.source for g in state.gaussians} == {"in"}
    assert state.fit_count == 0 and state.random_ratio == 0.02
    drive(teacher, ToyStudent(LOW, HIGH, seed=3), 250)
    state = teacher.curriculum_state()
    assert state.fit_count == 1
    sources = [g.source for g in state.gaussians]
    assert "in" in sources and "alp-gmm" in sources
    live = teacher.alp_gmm.mixture
    assert live is not None and sources.count("alp-gmm") == live.size
    # The live ALP-GMM has no bootstrap and no random sampling of its own.
    assert teacher.alp_gmm.rho == 0.0 and not teacher.alp_gmm.random_bootstrap


def test_composite_pick_is_proportional_to_alp(prior):
    teacher = new_again("again-p", prior)
    composite = teacher.composite()
    assert composite is not None
    rng = np.random.default_rng(0)
    picks = np.bincount([composite.pick(rng) for _ in range(20_000)], minlength=composite.size)
    expected = composite.alp / composite.alp.sum()
    assert np.allclose(picks / picks.sum(), expected, atol=0.02)


def test_live_alp_gmm_sees_every_episode(prior):
    teacher = new_again("again-t", prior)
    drive(teacher, ToyStudent(LOW, HIGH, seed=3), 300)
    assert len(teacher.alp_gmm.history) == 300 == teacher.episodes


def test_again_r_window_counts_only_in_tasks(prior):
    teacher = new_again("again-r", prior, rho_low=1.0)  # every task uniform, none from IN
    for _ in range(200):
        teacher.update(teacher.sample_task(), 1.0)
    state = teacher.curriculum_state()
    assert state.in_index == 0 and state.extra["window_size"] == 0
    teacher = new_again("again-r", prior, rho_low=0.0)
    for _ in range(60):
        teacher.update(teacher.sample_task(), 1.0)
    assert teacher.curriculum_state().in_index >= 1
    # A task the teacher never issued is not counted as drawn from IN.
    teacher = new_again("again-r", prior, rho_low=0.0)
    teacher.update([1.0, 1.0], 1.0)
    assert teacher.curriculum_state().extra["window_size"] == 0


def test_again_exports_the_live_prior(prior):
    teacher = new_again("again-r", prior)
    drive(teacher, ToyStudent(LOW, HIGH, seed=3), 500)
    exported = teacher.export_prior()
    assert len(exported.gmms) == 2


# -- the end of the expert curriculum (flowersteam/meta-acl egt.py, EGT.update, stop_R) --

SMALL_FITS = {"fit_rate": 20, "max_components": 3, "em_max_iter": 20}
"""The live ALP-GMM fits after 20 episodes (no bootstrap), so AGAIN-R's stop comes soon."""


def reward_of(task: np.ndarray) -> float:
    """Above every R of the handmade prior (0.5), varying so that the live fits see ALP."""
    return float(0.6 + 0.3 * np.sin(3.0 * task[0]) * np.cos(task[1]))


def step(teacher: AGAINTeacher, issued: bool = True) -> None:
    """One episode: a task the teacher issued, or (``issued=False``) one it did not."""
    task = teacher.sample_task() if issued else np.array([2.5, 0.5])
    teacher.update(task, reward_of(task))


def test_again_r_ends_the_expert_curriculum_250_episodes_after_the_last_gmm():
    """Counting starts with the first episode reported once IN-R sits on C's last GMM and
    the live ALP-GMM has been fitted; every episode counts (also those not drawn from IN);
    at the 250th the IN Gaussians are dropped for good and 10% of tasks are random."""
    teacher = new_again("again-r", handmade_prior([0.5, 0.5]), **SMALL_FITS)
    reached_last = first_fit = None
    episode = 0
    while episode < 20 or reached_last is None:
        episode += 1
        step(teacher, issued=episode % 3 != 0)
        state = teacher.curriculum_state()
        if reached_last is None and state.in_index == 1:
            reached_last = episode
        if first_fit is None and state.fit_count == 1:
            first_fit = episode
    assert reached_last is not None and first_fit == 20
    stop = max(reached_last, first_fit) + 250
    while episode < stop - 1:
        episode += 1
        step(teacher, issued=episode % 3 != 0)  # a third of them not from IN: they count
    state = teacher.curriculum_state()
    assert state.extra["in_stopped"] == 0.0 and state.extra["episodes_at_end"] == 249
    assert "in" in {g.source for g in state.gaussians} and state.random_ratio == 0.02
    step(teacher)
    state = teacher.curriculum_state()
    assert state.extra["in_stopped"] == 1.0 and state.extra["episodes_at_end"] == 250
    assert state.random_ratio == 0.1 and state.in_index == 1
    live = teacher.alp_gmm.mixture
    assert live is not None and len(state.gaussians) == live.size
    assert {g.source for g in state.gaussians} == {"alp-gmm"}
    fits = state.fit_count
    for _ in range(100):  # refits replace the live Gaussians; IN never comes back
        step(teacher)
    state = teacher.curriculum_state()
    assert state.fit_count > fits and {g.source for g in state.gaussians} == {"alp-gmm"}
    assert state.extra["episodes_at_end"] == 250 and state.random_ratio == 0.1


def test_again_r_counts_nothing_before_the_live_alp_gmm_is_fitted():
    """With a one-GMM C, IN-R starts on its last GMM: the count starts after the first fit."""
    teacher = new_again("again-r", handmade_prior([0.5]), stop_after=5, **SMALL_FITS)
    for _ in range(20):
        step(teacher)
    assert teacher.curriculum_state().extra["episodes_at_end"] == 0  # fitted on the 20th
    for _ in range(4):
        step(teacher)
    assert teacher.curriculum_state().extra["in_stopped"] == 0.0
    step(teacher)
    assert teacher.curriculum_state().extra["in_stopped"] == 1.0


def test_again_r_after_the_stop_is_the_live_alp_gmm_with_10_percent_random_tasks():
    """After the stop each task is uniform with probability 0.1, else drawn from the live
    ALP-GMM's GMM alone (ALP-proportional pick, clipped): replaying the teacher's own RNG
    reproduces every task."""
    teacher = new_again("again-r", handmade_prior([0.5]), stop_after=1, **SMALL_FITS)
    for _ in range(21):
        step(teacher)
    assert teacher.in_stopped
    live = teacher.alp_gmm.mixture
    assert live is not None
    rng = np.random.default_rng()
    rng.bit_generator.state = teacher.state_dict()["rng"]
    uniform = 0
    for _ in range(2000):  # no report: no refit, the same live GMM throughout
        if rng.random() < 0.1:
            uniform += 1
            expected = teacher.space.uniform(rng)
        else:
            expected = live.sample_task(rng, teacher.space)[0]
        assert np.array_equal(teacher.sample_task(), expected)
    assert 150 < uniform < 250


@pytest.mark.parametrize("split", [150, 275, 300])
def test_again_r_end_of_curriculum_resumes_exactly(split):
    """Mid-count (150), just past the stop (275), after it (300): identical futures."""
    prior = handmade_prior([0.5, 0.5])
    original = new_again("again-r", prior, **SMALL_FITS)
    for _ in range(split):
        step(original)
    saved = decode_state(encode_state(original.state_dict()))
    restored = new_again("again-r", prior, **SMALL_FITS)
    restored.load_state_dict(saved)
    for _ in range(200):
        task = original.sample_task()
        assert np.array_equal(restored.sample_task(), task)
        original.update(task, reward_of(task))
        restored.update(task, reward_of(task))
    assert original.in_stopped and restored.in_stopped
    assert same_state(restored.curriculum_state(), original.curriculum_state())


def test_again_r_states_from_before_the_stop_rule_continue_with_it_off():
    """A state saved by an earlier release has no stop keys: it loads into a teacher with
    the rule off (as the store pins it for such students) and never stops; today's
    default teacher refuses it rather than change its course."""
    prior = handmade_prior([0.5, 0.5])
    old = {**BEFORE_REFERENCE_CHECK["again-r"], **SMALL_FITS}
    original = new_again("again-r", prior, **old)
    for _ in range(100):
        step(original)
    state = original.state_dict()
    for key in ("advance_on_tie", "stop_at_end", "stop_after", "rho_after_stop"):
        del state["hyperparameters"][key]
    for key in ("episodes_at_end", "in_stopped"):
        del state["teacher"][key]
    restored = new_again("again-r", prior, **old)
    restored.load_state_dict(state)
    for _ in range(400):
        task = original.sample_task()
        assert np.array_equal(restored.sample_task(), task)
        original.update(task, reward_of(task))
        restored.update(task, reward_of(task))
    state_now = restored.curriculum_state()
    assert state_now.in_index == 1 and "in" in {g.source for g in state_now.gaussians}
    assert "in_stopped" not in state_now.extra and state_now.random_ratio == 0.02
    with pytest.raises(ValueError, match="hyperparameters"):
        new_again("again-r", prior, **SMALL_FITS).load_state_dict(state)
