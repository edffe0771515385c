"""Classroom AGAIN (Meta-ACL): the choice of an elder, the phases, state, bad input, toy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from student_worker.toy import ToyStudent, ToyStudentConfig
from teacher_service.teachers import (
    Elder,
    decode_state,
    encode_state,
    make_teacher,
    needs_classroom,
    needs_prior,
    teacher_hyperparameters,
)
from teacher_service.teachers.classroom import pretest_tasks, select_elder
from teacher_service.teachers.classroom_again import REFRESH_EVERY
from teacher_service.teachers.task_space import TaskSpace
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, handmade_prior, same_state

GRID = 2  # a 2 x 2 pre-test set: 4 tasks
PRETRAIN = 300


def elder(name, pretest, final, prior=None, episode=PRETRAIN):
    prior = prior or handmade_prior([0.2, 0.4, 0.6])
    return Elder(name, prior, np.asarray(pretest, float), episode, final)


def classroom():
    # Thresholds below the toy's early returns so that IN-R walks through C quickly.
    quick = handmade_prior([0.0, 0.0, 0.0])
    return [
        elder("far", [0.9, 0.9, 0.9, 0.9], [1.0, 1.0, 1.0, 1.0], quick),
        elder("near-weak", [0.0, 0.0, 0.1, 0.0], [0.2, 0.2, 0.2, 0.2], quick),
        elder("near-strong", [0.1, 0.0, 0.0, 0.0], [0.6, 0.6, 0.6, 0.6], quick),
    ]


def build(seed=3, **overrides):
    options = {
        "classroom": classroom(),
        "pretest_grid": GRID,
        "pretrain_episodes": PRETRAIN,
        "k": 2,
    }
    options.update(overrides)
    return make_teacher("classroom-again", LOW, HIGH, seed, TOY_REWARDS, **options)


def reward_of(task, step):
    return float(0.5 + 0.5 * math.sin(task[0] * 2.0 + task[1] + step * 0.003))


def run(teacher, steps, start=0):
    tasks = []
    for step in range(start, start + steps):
        task = teacher.sample_task()
        teacher.update(task, reward_of(task, step))
        tasks.append(task)
    return np.array(tasks)


# -- the selection -------------------------------------------------------------------


def test_k_nearest_by_pretest_then_best_by_final():
    pretests = [np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([3.0, 4.0])]
    finals = [np.array([1.0, 1.0]), np.array([5.0, 5.0]), np.array([9.0, 9.0])]
    names = ["a", "b", "c"]
    chosen = select_elder(np.array([0.0, 0.0]), pretests, finals, names, k=2)
    # The far elder "c" has the best final profile but is not among the 2 nearest.
    assert (chosen.name, chosen.chosen) == ("b", 1)
    assert chosen.neighbours == (0, 1)
    assert chosen.distances == (0.0, 1.0)
    assert chosen.scores == (2.0, 10.0)
    everyone = select_elder(np.array([0.0, 0.0]), pretests, finals, names, k=3)
    assert everyone.name == "c" and everyone.distances[2] == 5.0
    # k above the classroom's size: every elder is a candidate (as the reference reduces k).
    assert select_elder(np.array([0.0, 0.0]), pretests, finals, names, k=50) == everyone


def test_ties_distance_by_classroom_order_score_by_nearness():
    pretests = [np.array([1.0]), np.array([-1.0]), np.array([0.5])]
    finals = [np.array([2.0]), np.array([3.0]), np.array([2.0])]
    # Elders 0 and 1 are equidistant: the earlier one comes first, and k=2 keeps 2 and 0.
    chosen = select_elder(np.array([0.0]), pretests, finals, ["x", "y", "z"], k=2)
    assert chosen.neighbours == (2, 0)
    # Equal scores: the nearer elder wins (np.argmax over the neighbour order).
    assert chosen.name == "z"
    # Scores are rounded to 2 decimals first, so 2.004 ties with 2.0 and nearness decides.
    finals = [np.array([2.004]), np.array([0.0]), np.array([2.0])]
    assert select_elder(np.array([0.0]), pretests, finals, ["x", "y", "z"], k=2).name == "z"
    finals = [np.array([2.006]), np.array([0.0]), np.array([2.0])]
    assert select_elder(np.array([0.0]), pretests, finals, ["x", "y", "z"], k=2).name == "x"


def test_the_pretest_set_is_the_reference_grid():
    tasks = pretest_tasks(TaskSpace.from_bounds([0.0, 0.0], [3.0, 6.0]), 3)
    # np.linspace per dimension, ends included, the first dimension varying fastest.
    expected = [[x, y] for y in (0.0, 3.0, 6.0) for x in (0.0, 1.5, 3.0)]
    assert tasks.tolist() == expected


# -- the phases ----------------------------------------------------------------------


def test_pretraining_is_the_alp_gmm_with_the_same_seed():
    teacher = build(seed=5)
    plain = make_teacher("alp-gmm", LOW, HIGH, 5, TOY_REWARDS)
    assert np.array_equal(run(teacher, PRETRAIN + 40), run(plain, PRETRAIN + 40))
    state = teacher.curriculum_state()
    assert state.extra["phase"] == 0.0 and state.extra["pretest_due"] == 1.0
    assert state.fit_count == plain.curriculum_state().fit_count == 1


def test_pretest_switches_to_the_nearest_strong_elders_curriculum():
    teacher = build()
    run(teacher, PRETRAIN - 1)
    with pytest.raises(ValueError, match=r"after 300 pre-training episodes; .* has run 299"):
        teacher.receive_pretest([0.0] * 4)
    run(teacher, 1, start=PRETRAIN - 1)
    outcome = teacher.receive_pretest([0.0, 0.0, 0.0, 0.0])
    assert outcome.restart_student is False
    assert outcome.selection.name == "near-strong"
    assert outcome.selection.neighbours[:2] == (1, 2)
    assert outcome.selection.scores[:2] == (0.8, 2.4)
    state = teacher.curriculum_state()
    assert state.extra["phase"] == 1.0 and state.extra["elder"] == 2.0
    assert state.in_index == 0 and state.in_length == 3
    assert {g.source for g in state.gaussians} == {"in", "alp-gmm"}
    assert teacher.classroom_report()["selection"]["name"] == "near-strong"
    with pytest.raises(ValueError, match="already taken"):
        teacher.receive_pretest([0.0] * 4)
    # IN-R walks C and, at its end, the last IN GMM stays with refreshed LP values.
    run(teacher, 2000, start=PRETRAIN)
    state = teacher.curriculum_state()
    assert state.in_index == 2
    assert state.extra["in_refreshing"] == 1.0 and state.extra["in_refreshes"] >= 1
    assert state.random_ratio == 0.02
    assert any(g.source == "in" for g in state.gaussians)


def test_late_pretest_keeps_the_pretraining_behaviour_until_it_comes():
    late, plain = build(seed=9), make_teacher("alp-gmm", LOW, HIGH, 9, TOY_REWARDS)
    assert np.array_equal(run(late, PRETRAIN + 500), run(plain, PRETRAIN + 500))
    assert late.pretest_due
    late.receive_pretest([0.9, 0.9, 0.9, 0.9])
    assert late.classroom_report()["pretest_episode"] == PRETRAIN + 500
    assert late.curriculum_state().extra["pretest_episode"] == PRETRAIN + 500
    assert late.selection is not None and late.selection.name == "far"


def test_restart_flag_and_exclusions_are_reported():
    failed = elder("no-niche", [0.0] * 4, [1.0] * 4, handmade_prior([0.1]))
    # handmade priors have LP 0.5: an LP threshold of 0.6 leaves this elder without C.
    teacher = build(classroom=classroom(), restart_after_pretest=True)
    run(teacher, PRETRAIN)
    assert teacher.receive_pretest([0.0] * 4).restart_student is True
    regressed = elder("regressed", [0.5] * 4, [0.1] * 4)
    teacher = build(classroom=[*classroom(), regressed])
    assert "below its pre-test" in teacher.classroom_report()["excluded"]["regressed"]
    with pytest.raises(ValueError, match=r"no elder of the classroom can teach: no-niche: .*LP"):
        build(classroom=[failed], delta_lp=0.6)


def test_same_seed_same_tasks_across_the_phases():
    def story(seed):
        teacher = build(seed=seed)
        tasks = [run(teacher, PRETRAIN)]
        teacher.receive_pretest([0.1, 0.0, 0.0, 0.0])
        tasks.append(run(teacher, 700, start=PRETRAIN))
        return np.concatenate(tasks)

    assert np.array_equal(story(4), story(4))
    assert not np.array_equal(story(4), story(5))


@pytest.mark.parametrize("split", [150, 300, 320, 700, 1500])
def test_state_dict_restores_an_identical_future(split):
    """Pre-training, awaiting the pre-test (300), inside IN-R, and after C's end."""
    original = build()
    pretest = [0.05, 0.0, 0.0, 0.0]
    first = min(split, PRETRAIN)
    run(original, first)
    if split > PRETRAIN:
        original.receive_pretest(pretest)
        run(original, split - PRETRAIN, start=PRETRAIN)
    if split == 1500:  # this split must exercise the end-of-curriculum state
        assert original.curriculum_state().extra["in_refreshing"] == 1.0
    saved = decode_state(encode_state(original.state_dict()))
    restored = build()
    restored.load_state_dict(saved)
    assert same_state(restored.curriculum_state(), original.curriculum_state())
    step = split
    if split <= PRETRAIN:
        expected = run(original, PRETRAIN - split, start=split)
        assert np.array_equal(run(restored, PRETRAIN - split, start=split), expected)
        original.receive_pretest(pretest)
        restored.receive_pretest(pretest)
        step = PRETRAIN
    expected = run(original, 600, start=step)
    assert np.array_equal(run(restored, 600, start=step), expected)
    assert same_state(restored.curriculum_state(), original.curriculum_state())


def test_restoring_with_another_classroom_is_refused_and_changes_nothing():
    original = build()
    run(original, PRETRAIN)
    original.receive_pretest([0.0] * 4)
    saved = original.state_dict()
    other = build(classroom=classroom()[:2])
    before = encode_state(other.state_dict())
    with pytest.raises(ValueError, match="another classroom"):
        other.load_state_dict(saved)
    assert encode_state(other.state_dict()) == before


def test_after_cs_end_the_last_in_gmm_lp_is_refreshed_every_100_in_episodes():
    """again.py's end rule: every 100 IN-drawn episodes, each IN Gaussian's LP becomes
    the mean of the live ALP of the (last 100) episodes drawn from it, 0 if none."""
    teacher = build()
    run(teacher, PRETRAIN)
    teacher.receive_pretest([0.1, 0.0, 0.0, 0.0])
    expert = teacher.expert
    step = PRETRAIN
    while not expert.refreshing:
        run(teacher, 1, start=step)
        step += 1
    refreshes = 0
    for _ in range(1500):
        before = [list(w) for w in expert.alp_windows]
        due = expert.added_since_refresh == REFRESH_EVERY
        run(teacher, 1, start=step)
        step += 1
        assert expert.refreshes == refreshes + due
        if due:
            refreshes += 1
            expected = [float(np.mean(w)) if w else 0.0 for w in before]
            assert expert.refreshed_alp.tolist() == expected
            state = teacher.curriculum_state()
            in_lps = [g.alp for g in state.gaussians if g.source == "in"]
            assert in_lps == expected
    assert refreshes >= 1


# -- bad input -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("profile", "message"),
    [
        ([0.0] * 3, "has 3 returns, the pre-test set has 4 tasks"),
        ([0.0, math.nan, 0.0, 0.0], "non-finite return .* at task 1"),
        ([0.0, 0.0, math.inf, 0.0], "non-finite return .* at task 2"),
        ([[0.0, 0.0], [0.0, 0.0]], "flat list"),
        ("high", "list of numbers"),
    ],
)
def test_bad_pretests_are_refused_and_change_nothing(profile, message):
    teacher = build()
    run(teacher, PRETRAIN)
    before = encode_state(teacher.state_dict())
    with pytest.raises(ValueError, match=message):
        teacher.receive_pretest(profile)
    assert encode_state(teacher.state_dict()) == before
    assert teacher.curriculum_state().extra["phase"] == 0.0


@pytest.mark.parametrize(
    ("make_classroom", "message"),
    [
        (lambda: [], "the classroom is empty"),
        (lambda: None, "needs a classroom"),
        (lambda: {"elders": []}, "must be a list of elders"),
        (lambda: [elder("a", [0.0] * 3, [0.0] * 3)], "pretest profile has 3 returns"),
        (lambda: [elder("a", [0.0] * 4, [0.0] * 4, episode=10)], "pre-test at episode 10"),
        (lambda: [elder("a", [0.0] * 4, [0.0] * 4)] * 2, "names elders twice: a"),
        (
            lambda: [elder("a", [0.0] * 4, [0.0] * 4, handmade_prior([0.1], (-150, 350)))],
            "elder 'a': prior was recorded with reward_range",
        ),
        (lambda: [{"format": "nope"}], "not an elder of format"),
    ],
)
def test_bad_classrooms_are_refused(make_classroom, message):
    with pytest.raises(ValueError, match=message):
        build(classroom=make_classroom())


def test_bad_elders_are_refused():
    with pytest.raises(ValueError, match="final profile has 2 returns"):
        elder("a", [0.0] * 4, [0.0] * 2)
    with pytest.raises(ValueError, match="non-finite return"):
        elder("a", [0.0, math.nan, 0.0, 0.0], [0.0] * 4)
    with pytest.raises(ValueError, match="non-empty name"):
        elder("", [0.0] * 4, [0.0] * 4)
    one = elder("a", [0.0] * 4, [0.5] * 4)
    assert Elder.from_dict(one.to_dict()).to_dict() == one.to_dict()


def test_factory_takes_a_classroom_only_for_classroom_again(prior):
    assert needs_classroom("classroom-again") and not needs_prior("classroom-again")
    assert not needs_classroom("again-r")
    with pytest.raises(ValueError, match="takes no classroom"):
        make_teacher("alp-gmm", LOW, HIGH, 1, TOY_REWARDS, classroom=classroom())
    with pytest.raises(ValueError, match="takes a classroom, not a prior"):
        make_teacher("classroom-again", LOW, HIGH, 1, TOY_REWARDS, prior=prior)
    with pytest.raises(ValueError, match="hyperparameter k must be an integer"):
        build(k=0)
    defaults = teacher_hyperparameters("classroom-again")
    assert (defaults["k"], defaults["pretest_grid"], defaults["pretrain_episodes"]) == (
        5,
        15,
        20_000,
    )
    assert (defaults["delta_lp"], defaults["reward_window"], defaults["rho_low"]) == (
        0.2,
        10,
        0.02,
    )
    assert defaults["advance_on_tie"] and defaults["stop_at_end"]
    assert not defaults["restart_after_pretest"]


# -- the toy: a classroom of the new student's kind helps ------------------------------


def test_a_classroom_of_the_same_kind_helps_a_rotated_toy_student():
    """Elders of kind 2 (origin at the box's far corner) trained under ALP-GMM; a new
    kind-2 student under classroom-again masters more cells than under ALP-GMM alone."""
    config = ToyStudentConfig(cells_per_dim=5, rotation=2)
    low, high, pretrain, episodes = [0.0, 0.0], [1.0, 1.0], 500, 2500
    tasks = pretest_tasks(TaskSpace.from_bounds(low, high), 5)

    def profile(student):
        return [student.competence[student.cell_of(t)] / 100 for t in tasks]

    elders = []
    for seed in range(3):
        teacher = make_teacher("alp-gmm", low, high, 100 + seed, TOY_REWARDS)
        student = ToyStudent(low, high, seed, config)
        for episode in range(episodes):
            if episode == pretrain:
                pre = profile(student)
            task = teacher.sample_task()
            teacher.update(task, student.episode(task))
        elders.append(Elder(f"e{seed}", teacher.export_prior(), pre, pretrain, profile(student)))
    gains = []
    for seed in (20, 21):
        scores = []
        for name in ("classroom-again", "alp-gmm"):
            options = {}
            if name == "classroom-again":
                options = {"classroom": elders, "pretest_grid": 5, "pretrain_episodes": pretrain}
            teacher = make_teacher(name, low, high, seed, TOY_REWARDS, **options)
            student = ToyStudent(low, high, seed, config)
            for episode in range(episodes):
                if episode == pretrain and name == "classroom-again":
                    teacher.receive_pretest(profile(student))
                task = teacher.sample_task()
                teacher.update(task, student.episode(task))
            scores.append(student.score())
        gains.append(scores[0] - scores[1])
    assert min(gains) >= 0 and sum(gains) > 0, gains
    print("classroom-again minus alp-gmm, % of cells mastered:", gains)
