"""Behaviour every teacher shares: determinism, exact state round-trip, input validation."""

import math

import numpy as np
import pytest

from teacher_service.teachers import (
    TEACHER_NAMES,
    decode_state,
    encode_state,
    make_teacher,
    needs_prior,
    teacher_hyperparameters,
)
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, same_state

FAST = {"update_rate": 100, "reward_window": 20}  # IN advances within a short test
# GoalGAN and Setter-Solver: successes among these [0, 1.5] returns (every GoalGAN goal
# not mastered counts as intermediate, so that its GAN trains), networks small and fast.
NEURAL = {
    "goal-gan": {
        "success_threshold": 0.75,
        "goid_lb": 0.0,
        "gg_update_size": 20,
        "gan_train_iters": 20,
        "gan_pretrain_iters": 20,
        "gan_generator_hidden": 16,
        "gan_discriminator_hidden": 16,
    },
    "setter-solver": {
        "success_threshold": 0.75,
        "ss_update_frequency": 20,
        "setter_hidden_size": 8,
    },
}


def classroom_of(prior):
    """Two elders on ``prior``, with a 2 x 2 pre-test grid, for the generic tests."""
    from teacher_service.teachers import Elder

    parsed = prior
    return [
        Elder(f"elder-{i}", parsed, np.full(4, 0.1 * i), 200, np.full(4, 0.5 + 0.1 * i))
        for i in range(2)
    ]


def build(name, prior, seed=7):
    extra = {}
    if needs_prior(name):
        extra = {"prior": prior, **FAST}
    if name == "classroom-again":
        extra = {
            "classroom": classroom_of(prior),
            "pretest_grid": 2,
            "pretrain_episodes": 200,
            "delta_lp": 0.0,
        }
    if name == "oracle":
        extra = {"reward_threshold": 0.5, "window": 20}
    if name == "adr":  # thresholds these [0, 1.5] returns cross (the default 180 is raw walker)
        extra = {"max_reward_threshold": 0.3, "min_reward_threshold": 0.05}
    extra.update(NEURAL.get(name, {}))
    if name == "self-paced":  # updates every 40 episodes, valued by an in-process critic
        extra = {"sp_update_frequency": 40, "sp_update_offset": 40}
        teacher = make_teacher(name, LOW, HIGH, seed, TOY_REWARDS, **extra)
        teacher.set_value_estimator(lambda obs: 1.0 + np.sin(obs[:, 0] + 0.5 * obs[:, 1]))
        return teacher
    return make_teacher(name, LOW, HIGH, seed, TOY_REWARDS, **extra)


def reward_of(task, step):
    """A deterministic, slowly changing reward: the same sequence for every copy."""
    return float(0.5 + 0.5 * math.sin(task[0] * 2.0 + task[1] + step * 0.003))


def run(teacher, steps, start=0):
    tasks = []
    for step in range(start, start + steps):
        task = teacher.sample_task()
        teacher.update(task, reward_of(task, step))
        tasks.append(task)
    return np.array(tasks)


@pytest.mark.parametrize("name", TEACHER_NAMES)
def test_same_seed_same_tasks_and_inside_the_box(name, prior):
    first = run(build(name, prior), 400)
    second = run(build(name, prior), 400)
    other = run(build(name, prior, seed=8), 400)
    assert np.array_equal(first, second)
    assert not np.array_equal(first, other)
    assert np.all(first >= LOW) and np.all(first <= HIGH)


@pytest.mark.parametrize("name", TEACHER_NAMES)
@pytest.mark.parametrize("split", [137, 250, 251, 310])
def test_state_dict_restores_an_identical_future(name, split, prior):
    """Mid-window (137), right after a refit (250), just past it, inside IN-R's window."""
    original = build(name, prior)
    run(original, split)
    saved = decode_state(encode_state(original.state_dict()))  # bytes, no pickle
    expected = run(original, 300, start=split)
    restored = build(name, prior)
    restored.load_state_dict(saved)
    assert np.array_equal(run(restored, 300, start=split), expected)
    assert same_state(restored.curriculum_state(), original.curriculum_state())


@pytest.mark.parametrize("name", TEACHER_NAMES)
def test_state_is_plain_values_and_arrays(name, prior):
    teacher = build(name, prior)
    run(teacher, 260)

    def check(node):
        if isinstance(node, dict):
            assert all(isinstance(k, str) for k in node)
            for value in node.values():
                check(value)
        elif isinstance(node, list | tuple):
            for value in node:
                check(value)
        else:
            assert node is None or isinstance(node, bool | int | float | str | np.ndarray)

    check(teacher.state_dict())


@pytest.mark.parametrize("name", TEACHER_NAMES)
def test_bad_updates_raise_and_change_nothing(name, prior):
    teacher = build(name, prior)
    run(teacher, 120)
    before = encode_state(teacher.state_dict())
    bad_calls = [
        ([1.0], 0.5, "dimensions"),
        ([1.0, 2.0, 3.0], 0.5, "dimensions"),
        ([np.nan, 1.0], 0.5, "finite"),
        ([4.0, 1.0], 0.5, "outside the task space"),
        ([1.0, -0.5], 0.5, "outside the task space"),
        ([1.0, 2.0], math.nan, "finite"),
        ([1.0, 2.0], math.inf, "finite"),
        ([1.0, 2.0], "high", "real number"),
        ("task", 0.5, "numbers"),
    ]
    for task, reward, message in bad_calls:
        with pytest.raises(ValueError, match=message):
            teacher.update(task, reward)
    assert encode_state(teacher.state_dict()) == before


@pytest.mark.parametrize("name", TEACHER_NAMES)
def test_bad_states_raise_and_change_nothing(name, prior):
    teacher = build(name, prior)
    run(teacher, 260)
    before = encode_state(teacher.state_dict())
    good = teacher.state_dict()
    other_algorithm = "random" if name != "random" else "oracle"
    cases = [
        ({**good, "algorithm": other_algorithm}, "belongs to a"),
        ({**good, "version": 0}, "version"),
        ({**good, "task_space": {"low": [0, 0], "high": [1, 1]}}, "task space"),
        ({**good, "hyperparameters": {"nonsense": 1}}, "hyperparameters"),
        ("not a state", "must be a dict"),
    ]
    if name != "random":
        cases.append(({**good, "teacher": {}}, f"invalid {name}"))
    for state, message in cases:
        with pytest.raises(ValueError, match=message):
            teacher.load_state_dict(state)
        assert encode_state(teacher.state_dict()) == before
    with pytest.raises(ValueError, match="not an encoded teacher state"):
        decode_state(b"garbage")


def test_factory_errors_name_the_problem(prior):
    with pytest.raises(ValueError, match="unknown teacher 'alp_gmm'; choose one of: random"):
        make_teacher("alp_gmm", LOW, HIGH, 1)
    with pytest.raises(ValueError, match=r"unknown hyperparameter.*'alp-gmm'.*rho"):
        make_teacher("alp-gmm", LOW, HIGH, 1, rh0=0.2)
    with pytest.raises(ValueError, match="takes no prior"):
        make_teacher("alp-gmm", LOW, HIGH, 1, TOY_REWARDS, prior=prior)
    with pytest.raises(ValueError, match="low < high"):
        make_teacher("random", [0, 3], [3, 3], 1)
    with pytest.raises(ValueError, match="seed"):
        make_teacher("random", LOW, HIGH, -1)


def test_paper_defaults_are_named_hyperparameters():
    assert teacher_hyperparameters("alp-gmm") == {
        "rho": 0.1,
        "fit_rate": 250,
        "min_components": 2,
        "max_components": 10,
        "random_bootstrap": True,
        "em_max_iter": 100,
        "gmm_backend": "numpy",
    }
    # IN-R: the reference scripts' window of 10 returns, advancing on ">".
    assert teacher_hyperparameters("in-r") == {
        "delta_lp": 0.1,
        "update_rate": 250,
        "reward_window": 10,
        "advance_on_tie": False,
    }
    again = teacher_hyperparameters("again-r")
    assert again["rho_low"] == 0.02 and again["delta_lp"] == 0.1 and again["fit_rate"] == 250
    assert again["reward_window"] == 10 and again["advance_on_tie"] is False
    assert (again["stop_at_end"], again["stop_after"], again["rho_after_stop"]) == (
        True,
        250,
        0.1,
    )
    assert "stop_at_end" not in teacher_hyperparameters("again-t")
    oracle = teacher_hyperparameters("oracle")
    # The reference Oracle: covariance diag(0.05) in task units, 50 means, ">= 230".
    assert (oracle["variance"], oracle["std"], oracle["n_steps"]) == (0.05, None, 49)
    assert (oracle["window"], oracle["reward_threshold"], oracle["advance_on_tie"]) == (
        50,
        230.0,
        True,
    )
    assert set(TEACHER_NAMES) == {
        "random",
        "oracle",
        "alp-gmm",
        "in-p",
        "in-t",
        "in-r",
        "again-p",
        "again-t",
        "again-r",
        "classroom-again",
        "self-paced",
        "adr",
        "covar-gmm",
        "riac",
        "goal-gan",
        "setter-solver",
    }


@pytest.mark.parametrize("name", TEACHER_NAMES)
def test_introspection_predicts_refits_and_tracks_curriculum_changes(name, prior):
    """``curriculum_version`` changes exactly when ``curriculum_state`` shows another
    mixture or position, and ``next_update_refits`` says beforehand when a fit comes."""
    teacher = build(name, prior)

    def shown(t):
        state = t.curriculum_state()
        return state.fit_count, state.in_index, [(g.mean, g.alp) for g in state.gaussians]

    changes = refits = 0
    for step in range(600):
        version, before = teacher.curriculum_version(), shown(teacher)
        fits_before = teacher.curriculum_state().fit_count
        predicted = teacher.next_update_refits()
        task = teacher.sample_task()
        teacher.update(task, reward_of(task, step) * 1.5)
        changed = teacher.curriculum_version() != version
        assert changed == (shown(teacher) != before), step
        assert predicted == (teacher.curriculum_state().fit_count > fits_before), step
        changes += changed
        refits += predicted
    assert changes > 0 or name in ("random", "in-p")  # IN-P pools C: nothing moves
    assert refits > 0 or teacher.curriculum_state().fit_count == 0


def test_only_a_teacher_that_takes_a_pretest_receives_one():
    """The service asks the teacher (its ``takes_pretest`` hook), not its type."""
    from teacher_service.teachers.factory import REGISTRATIONS

    takers = {name for name, r in REGISTRATIONS.items() if r.cls.takes_pretest}
    assert takers == {"classroom-again"}
    teacher = make_teacher("alp-gmm", [0.0, 0.0], [1.0, 1.0], seed=1)
    with pytest.raises(ValueError, match="takes no pre-test"):
        teacher.receive_pretest([0.0] * 4)
