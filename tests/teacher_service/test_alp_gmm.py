"""ALP-GMM (AGAIN appendix A, Alg. 1) on the toy student."""

import json

import numpy as np
import pytest

from student_worker.toy import ToyStudent
from teacher_service.teachers import ALPGMMTeacher, make_teacher
from teacher_service.teachers.gaussians import ALPMixture
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, drive


def new_teacher(seed=1, **kwargs) -> ALPGMMTeacher:
    teacher = make_teacher("alp-gmm", LOW, HIGH, seed, TOY_REWARDS, **kwargs)
    assert isinstance(teacher, ALPGMMTeacher)
    return teacher


def test_bootstrap_is_uniform_then_fits_every_fit_rate():
    teacher = new_teacher(fit_rate=100)
    student = ToyStudent(LOW, HIGH, seed=0)
    drive(teacher, student, 99)
    assert teacher.fit_count == 0
    assert teacher.curriculum_state().random_ratio == 1.0
    drive(teacher, student, 1)
    assert teacher.fit_count == 1
    drive(teacher, student, 250)
    assert teacher.fit_count == 3
    assert [episode for episode, _ in teacher.fits] == [100, 200, 300]
    state = teacher.curriculum_state()
    assert state.random_ratio == 0.1
    assert 2 <= len(state.gaussians) <= 10
    assert pytest.approx(sum(g.weight for g in state.gaussians)) == 1.0
    assert all(len(g.mean) == 2 and len(g.covariance) == 2 for g in state.gaussians)


def test_fit_keeps_the_lowest_aic_mixture():
    import copy

    from sklearn.mixture import GaussianMixture

    teacher = new_teacher(fit_rate=200)
    rng = np.random.default_rng(5)
    # Three separated clusters with distinct progress: AIC should not pick one blob.
    centres = [(0.5, 1.0), (2.5, 5.0), (1.5, 3.0)]
    for i in range(200):
        if i == 199:
            fit_seed = int(copy.deepcopy(teacher._rng).integers(2**31 - 1))
        task = np.clip(rng.normal(centres[i % 3], 0.05), LOW, HIGH)
        teacher.update(task, float(i % 3) / 2)
    window = np.column_stack([teacher.history.tasks, teacher.history.alps])
    aics = {
        k: GaussianMixture(k, covariance_type="full", random_state=fit_seed).fit(window).aic(window)
        for k in range(2, 11)
    }
    kept = teacher.mixture
    assert kept is not None
    assert kept.size == min(aics, key=aics.__getitem__)
    assert kept.size >= 3


def test_samples_follow_alp_and_stay_in_box():
    teacher = new_teacher(rho=0.0)
    # One Gaussian with no progress, one with progress: only the second is sampled.
    means = np.array([[0.5, 1.0, 0.0], [2.5, 5.0, 0.4]])
    covariances = np.stack([np.diag([0.01, 0.01, 1e-4])] * 2)
    teacher.fits.append((0, ALPMixture(np.array([0.9, 0.1]), means, covariances)))
    tasks = np.array([teacher.sample_task() for _ in range(500)])
    assert np.all(tasks >= LOW) and np.all(tasks <= HIGH)
    assert np.allclose(tasks.mean(axis=0), [2.5, 5.0], atol=0.05)


def test_uniform_pick_when_no_gaussian_has_progress():
    mixture = ALPMixture(np.array([0.5, 0.5]), np.zeros((2, 3)), np.stack([np.eye(3)] * 2))
    rng = np.random.default_rng(0)
    picks = [mixture.pick(rng) for _ in range(2000)]
    assert 0.45 < np.mean(picks) < 0.55


def test_clipping_keeps_wide_gaussians_inside_the_box():
    teacher = new_teacher(rho=0.0)
    means = np.array([[3.0, 6.0, 0.5], [0.0, 0.0, 0.5]])
    covariances = np.stack([np.diag([4.0, 9.0, 0.01])] * 2)
    teacher.fits.append((0, ALPMixture(np.array([0.5, 0.5]), means, covariances)))
    tasks = np.array([teacher.sample_task() for _ in range(2000)])
    assert tasks.min() >= 0 and np.all(tasks.max(axis=0) <= HIGH)


def test_export_prior_is_versioned_json_with_r_raw(first_run):
    teacher, prior = first_run
    decoded = json.loads(json.dumps(prior))
    assert decoded["format"] == "classroom.prior" and decoded["version"] == 1
    assert decoded["task_space"] == {"low": LOW, "high": HIGH}
    assert len(decoded["gmms"]) == teacher.fit_count == 12
    # R_raw[t]: mean of the last 50 normalised returns while GMM t was current.
    rewards = teacher.history.rewards
    for t, gmm in enumerate(decoded["gmms"]):
        end = decoded["gmms"][t + 1]["episode"] if t + 1 < len(decoded["gmms"]) else 3000
        assert gmm["reward_mean"] == pytest.approx(np.mean(rewards[end - 50 : end]))
    # The last GMM was fitted at episode 3000: no episode under it, the 50 before stand in.
    assert decoded["gmms"][-1]["episode"] == 3000


def test_alp_gmm_beats_random_on_the_toy_student():
    scores = {}
    for name in ("alp-gmm", "random"):
        results = []
        for seed in range(2):
            student = ToyStudent(LOW, HIGH, seed=seed)
            teacher = make_teacher(name, LOW, HIGH, seed, TOY_REWARDS)
            drive(teacher, student, 5000)
            results.append(student.score())
        scores[name] = np.mean(results)
    assert scores["alp-gmm"] > scores["random"] + 3


def test_hyperparameter_validation():
    for kwargs, message in [
        ({"rho": 1.5}, "rho must be a probability"),
        ({"fit_rate": 5}, "fit_rate"),
        ({"min_components": 1}, "min_components"),
        ({"max_components": 1}, "min_components"),
        ({"em_max_iter": 0}, "em_max_iter"),
    ]:
        with pytest.raises(ValueError, match=message):
            new_teacher(**kwargs)
