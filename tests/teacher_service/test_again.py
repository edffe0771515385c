"""AGAIN-P / T / R: IN mixed with a low-exploration ALP-GMM (AGAIN appendix B, Alg. 5)."""

import numpy as np

from student_worker.toy import ToyStudent
from teacher_service.teachers import AGAINTeacher, Prior, make_teacher
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, drive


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
    exported = Prior.from_dict(teacher.export_prior())
    assert len(exported.gmms) == 2
