"""Covar-GMM (TeachMyAgent's ``teachers/algos/covar_gmm.py``): GMMs over (task, time,
return), learning progress from the time-return covariance."""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest

from teacher_service.teachers import make_teacher, teacher_hyperparameters
from teacher_service.teachers.covar_gmm import CovarGMMTeacher, CovarMixture
from teacher_service.teachers.gmm_fit import GMMFitJob, fit_in_process
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS
from tests.teacher_service.teachmyagent_helpers import (
    check_service_restart,
    check_state_round_trip,
    drive,
    toy,
)

FAST = {"fit_rate": 60, "max_components": 4, "em_max_iter": 30}


def covar(seed: int = 1, reward_range=TOY_REWARDS, **kwargs: Any) -> CovarGMMTeacher:
    teacher = make_teacher("covar-gmm", LOW, HIGH, seed, reward_range, **kwargs)
    assert isinstance(teacher, CovarGMMTeacher)
    return teacher


def test_defaults_are_the_benchmarks():
    assert teacher_hyperparameters("covar-gmm") == {
        "rho": 0.1,
        "fit_rate": 150,
        "min_components": 2,
        "max_components": 14,
        "nb_bootstrap": None,
        "absolute_lp": False,
        "scale_reward": False,
        "em_max_iter": 100,
        "gmm_backend": "sklearn",
    }


def test_vectors_carry_the_time_in_the_batch_and_the_raw_return():
    teacher = covar(reward_range=(0.0, 1.0), **FAST)
    rng = np.random.default_rng(0)
    rewards = rng.uniform(-5, 5, 59)  # outside the reward range: kept raw
    for reward in rewards:
        teacher.update(teacher.sample_task(), float(reward))
    np.testing.assert_array_equal(teacher.window[:, 2], np.arange(0, 1, 1 / 60)[:59])
    np.testing.assert_array_equal(teacher.window[:, 3], rewards)
    scaled = covar(scale_reward=True, **FAST)
    for reward in rewards:
        scaled.update(scaled.sample_task(), float(reward))
    np.testing.assert_array_equal(scaled.window[:, 3], np.clip(rewards, 0, 1))


def test_fits_every_fit_rate_after_the_bootstrap_and_says_so_beforehand():
    teacher = covar(nb_bootstrap=120, **FAST)
    student = toy()
    fits_at = []
    for episode in range(1, 301):
        predicted = teacher.next_update_refits()
        before = teacher.fit_count
        if episode <= 120:
            assert teacher.curriculum_state().random_ratio == 1.0
        drive(teacher, student, 1)
        assert predicted == (teacher.fit_count > before)
        if predicted:
            fits_at.append(episode)
    assert fits_at == [120, 180, 240, 300]  # none at 60: the bootstrap lasts 120
    assert teacher.curriculum_state().random_ratio == 0.1
    assert teacher.curriculum_version() == teacher.fit_count == 4


@pytest.mark.parametrize("backend", ["numpy", "sklearn"])
def test_a_fit_is_the_references_lowest_aic_mixture_on_the_last_window(backend):
    from sklearn.mixture import GaussianMixture

    teacher = covar(seed=42, gmm_backend=backend, **FAST)
    drive(teacher, toy(), 120)
    window = teacher.window
    gmms = [
        GaussianMixture(k, covariance_type="full", max_iter=30, random_state=42).fit(window)
        for k in range(2, 5)
    ]
    best = min(gmms, key=lambda g: g.aic(window))
    assert teacher.mixture is not None and teacher.mixture.size == best.n_components
    np.testing.assert_allclose(teacher.mixture.means, best.means_, atol=1e-6)
    # Learning progress: the positive part of cov(time, return) of each Gaussian.
    np.testing.assert_allclose(
        teacher.mixture.lp, np.maximum(best.covariances_[:, -2, -1], 0), atol=1e-8
    )


def _mixture(covariances_tr: list[float], absolute_lp: bool) -> CovarMixture:
    means = np.array([[0.5, 1.0, 0.5, 0.3], [2.5, 5.0, 0.5, 0.3]])
    covariances = np.array([np.eye(4) * 0.01 for _ in covariances_tr])
    for c, value in zip(covariances, covariances_tr, strict=True):
        c[2, 3] = c[3, 2] = value
    return CovarMixture(np.array([0.5, 0.5]), means, covariances, absolute_lp)


def test_gaussians_are_picked_by_the_time_return_covariance():
    rng = np.random.default_rng(1)
    # Positive part: the Gaussian whose return falls over time gets no task.
    mixture = _mixture([0.004, -0.008], absolute_lp=False)
    np.testing.assert_array_equal(mixture.lp, [0.004, 0.0])
    tasks = np.array([mixture.sample_task(rng) for _ in range(300)])
    assert np.all(tasks[:, 0] < 1.5)
    # Absolute: |cov|, so the falling one gets two thirds.
    mixture = _mixture([0.004, -0.008], absolute_lp=True)
    tasks = np.array([mixture.sample_task(rng) for _ in range(3000)])
    assert np.mean(tasks[:, 0] > 1.5) == pytest.approx(2 / 3, abs=0.03)
    # No progress anywhere: uniform pick.
    mixture = _mixture([-0.001, 0.0], absolute_lp=False)
    tasks = np.array([mixture.sample_task(rng) for _ in range(3000)])
    assert np.mean(tasks[:, 0] > 1.5) == pytest.approx(0.5, abs=0.03)
    assert tasks.shape == (3000, 2)  # time and return dropped


def test_refits_go_through_the_fitter_as_a_small_picklable_job():
    teacher = covar(**FAST)
    jobs: list[GMMFitJob] = []

    def fitter(job: GMMFitJob):
        jobs.append(pickle.loads(pickle.dumps(job)))
        return fit_in_process(job)

    teacher.use_fitter(fitter)
    drive(teacher, toy(), 120)
    assert len(jobs) == 2 and teacher.fit_count == 2
    assert jobs[-1].window.shape == (60, 4) and jobs[-1].seed == 1
    np.testing.assert_array_equal(jobs[-1].window, teacher.window)


def test_it_learns_the_toy_and_is_deterministic():
    runs = [drive(covar(seed=3, **FAST), toy(), 600) for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], drive(covar(seed=4, **FAST), toy(), 600))
    teacher, student = covar(seed=3), toy()
    drive(teacher, student, 3000)
    assert teacher.fit_count == 20 and student.score() > 5


def test_state_round_trip_mid_run_continues_exactly():
    teacher = check_state_round_trip("covar-gmm", FAST, split=170, rest=150)
    assert teacher.fit_count == 5


@pytest.mark.parametrize(
    ("hyperparameters", "expected"),
    [
        ({"fit_rate": 5}, r"fit_rate \(5\) must be at least max_components"),
        ({"min_components": 1}, "min_components"),
        ({"min_components": 6, "max_components": 3}, "must not exceed"),
        ({"nb_bootstrap": 0}, "nb_bootstrap must be an integer"),
        ({"rho": 1.5}, r"rho must be a probability in \[0, 1\]"),
        ({"absolute_lp": 1}, "absolute_lp must be true or false"),
        ({"gmm_backend": "torch"}, "unknown GMM backend 'torch'"),
    ],
)
def test_bad_hyperparameters_are_refused(hyperparameters: dict[str, Any], expected: str):
    with pytest.raises(ValueError, match=expected):
        covar(**hyperparameters)


def test_through_a_real_service_that_restarts(tmp_path):
    check_service_restart(tmp_path, "covar-gmm", FAST, before=250, after=100)
