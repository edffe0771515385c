"""Self-Paced (SPDL): its KL-constrained step, its update points, its state, its inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teacher_service.teachers import decode_state, encode_state, make_teacher
from teacher_service.teachers import self_paced as sp
from teacher_service.teachers.base import EpisodeData
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS

FAST = {"sp_update_frequency": 10, "sp_update_offset": 20}


def teacher(seed: int = 3, **hyperparameters):
    return make_teacher("self-paced", LOW, HIGH, seed, TOY_REWARDS, **{**FAST, **hyperparameters})


def feed(t, episodes: int, values, steps: int = 1) -> list[np.ndarray]:
    """Sample/update ``episodes`` times, the task as observation, ``values(obs)`` asked."""
    tasks = []
    for _ in range(episodes):
        task = t.sample_task()
        wanted = t.value_request(EpisodeData(steps, task))
        answer = None if wanted is None else np.asarray(values(wanted), dtype=np.float64)
        t.update_episode(task, 0.0, EpisodeData(steps, task, answer))
        tasks.append(task)
    return tasks


def kl_to_target(t) -> float:
    return t.curriculum_state().extra["kl_to_target"]


def test_high_values_move_the_distribution_toward_the_target():
    """A student that masters everything: alpha = zeta * mean(V) / KL pulls the Gaussian
    from the easy corner to the target (the whole box). (With the benchmark's zeta of
    0.05 the pull is weak next to the noise of 50 values; 1 makes the test quick.)"""
    t = teacher(initial_mean=[0.05, 0.05], zeta=1.0, sp_update_frequency=50)
    start = kl_to_target(t)
    feed(t, 2000, lambda obs: np.ones(len(obs)))
    state = t.curriculum_state()
    assert state.extra["updates"] == t.iterations > 30
    assert kl_to_target(t) < 0.2 * start
    mean = np.array(state.gaussians[0].mean)
    assert np.all(np.abs(mean - np.array([1.5, 3.0])) < np.array([0.5, 1.0]))


def test_low_values_hold_the_distribution():
    t = teacher(initial_mean=[0.05, 0.05])
    before = (t.mean.copy(), t.chol.copy())
    feed(t, 200, lambda obs: np.zeros(len(obs)))  # nothing learnt: alpha 0, no gradient
    assert t.iterations > 10 and t.moves == 0 == t.curriculum_version()
    assert np.array_equal(t.mean, before[0]) and np.array_equal(t.chol, before[1])


def test_values_pull_the_distribution_to_where_they_are_high():
    t = teacher(initial_mean=[0.5, 0.5], zeta=0.0)  # no pull toward the target
    feed(t, 300, lambda obs: np.exp(-np.sum((obs - [2.5, 1.0]) ** 2, axis=1)))
    mean = np.array(t.curriculum_state().gaussians[0].mean)
    assert np.linalg.norm(mean - [2.5, 1.0]) < np.linalg.norm(np.array([1.5, 3.0]) - [2.5, 1.0])
    assert np.linalg.norm(mean - [2.5, 1.0]) < 1.0


def test_every_step_keeps_the_reference_line_search_rule():
    """Accepted: KL(old || new) <= 1.5 max_kl, or an objective that did not decrease (the
    reference's ``or``); a step is scaled to a quadratic KL of max_kl, so most stay near."""
    kls = []
    for seed in range(4):
        t = teacher(seed=seed, max_kl=0.3)
        for _ in range(300):
            before = (t.mean.copy(), sp._cholesky(t.chol, 2))
            iterations = t.iterations
            feed(t, 1, lambda obs: np.exp(-np.sum((obs - [2.5, 5.0]) ** 2 / [1, 4], axis=1)))
            if t.iterations == iterations or t.moves == 0:
                continue
            kl = sp._kl(before[0], before[1], t.mean, sp._cholesky(t.chol, 2))
            extra = t.curriculum_state().extra
            assert math.isclose(kl, extra["step_kl"], rel_tol=1e-9, abs_tol=1e-12)
            assert kl <= 1.5 * 0.3 + 1e-12 or extra["step_gain"] >= 0
            kls.append(kl)
    assert len(kls) > 50
    assert np.median(kls) <= 1.5 * 0.3


def test_updates_come_at_the_step_counts_and_skip_the_running_episode():
    """Every 10 steps from step 20 (the reference's ``step_counter >= offset and
    step_counter % frequency == 0``), from the episodes reported before the one whose
    steps pass the point; an episode passing two points updates once."""
    t = teacher()
    seen = []
    for episode, steps in enumerate([7, 7, 7, 2, 1, 25, 3, 3]):
        task = t.sample_task()
        wanted = t.value_request(EpisodeData(steps, task))
        seen.append(None if wanted is None else len(wanted))
        values = None if wanted is None else np.full(len(wanted), 0.5)
        t.update_episode(task, 0.0, EpisodeData(steps, task, values))
        assert t.steps == sum([7, 7, 7, 2, 1, 25, 3, 3][: episode + 1])
    # steps: 7, 14, 21 (passes 20: the 2 episodes before; this one joins the emptied
    # buffer after the update), 23, 24, 49 (passes 30 and 40: once, from 3 episodes),
    # 52 (passes 50: from 1), 55.
    assert seen == [None, None, 2, None, None, 3, 1, None]
    assert t.iterations == 3


def test_value_request_is_the_buffer_and_changes_nothing():
    t = teacher()
    observations = [np.array([i, -i, 2.0 * i]) for i in range(3)]
    for obs in observations:  # 15 steps
        t.update_episode(t.sample_task(), 0.1, EpisodeData(5, obs))
    before = encode_state(t.state_dict())
    wanted = t.value_request(EpisodeData(5, observations[0]))  # 20: the first update
    np.testing.assert_array_equal(wanted, np.array(observations))
    assert encode_state(t.state_dict()) == before
    assert t.value_request(EpisodeData(4, observations[0])) is None  # 19 < 20


def test_bad_episode_data_and_values_are_refused_changing_nothing():
    t = teacher()
    # 21 steps: the 3rd episode updated (from 2) and is buffered; 5 more are no update.
    feed(t, 3, lambda obs: np.ones(len(obs)), steps=7)
    task = t.sample_task()
    before = encode_state(t.state_dict())
    good = np.array([1.0, 2.0])
    cases = [
        (EpisodeData(0, good), "steps"),
        (EpisodeData(True, good), "steps"),
        (EpisodeData(5, None), "initial observation"),
        (EpisodeData(5, np.array([1.0, np.nan])), "finite"),
        (EpisodeData(5, np.array([1.0, 2.0, 3.0])), "earlier ones have 2"),
        (EpisodeData(5, np.zeros(0)), "1 to"),
        (EpisodeData(10, good), "needs the student's values"),  # passes 30: values due
        (EpisodeData(10, good, np.ones(2)), "asked for 1 values"),  # the 3rd episode's
        (EpisodeData(10, good, np.array([np.inf])), "finite"),
    ]
    for episode, message in cases:
        with pytest.raises(ValueError, match=message):
            t.update_episode(task, 0.5, episode)
        assert encode_state(t.state_dict()) == before
    with pytest.raises(ValueError, match="finite"):
        t.update_episode(task, math.nan, EpisodeData(5, good))
    assert encode_state(t.state_dict()) == before


@pytest.mark.parametrize(
    ("hyperparameters", "message"),
    [
        ({"std_lower_bound": 0.1}, "set together"),
        ({"kl_threshold": 1.0}, "set together"),
        ({"max_kl": 0.0}, "max_kl"),
        ({"sp_update_frequency": 0}, "sp_update_frequency"),
        ({"sp_update_offset": -1}, "sp_update_offset"),
        ({"initial_std": 0.0}, "initial_std"),
        ({"target_std": 11.0}, "target_std"),
        ({"initial_mean": [0.5]}, "initial_mean"),
        ({"target_mean": [0.5, 1.5]}, "target_mean"),
        ({"max_context_buffer_size": 0}, "max_context_buffer_size"),
        ({"zeta": -0.1}, "zeta"),
        ({"cg_iterations": 0}, "cg_iterations"),
        ({"line_search_steps": 1.5}, "line_search_steps"),
        ({"reset_contexts": "yes"}, "reset_contexts"),
        ({"discount_factor": 0.99}, "unknown hyperparameter"),
    ],
)
def test_bad_hyperparameters_are_refused(hyperparameters, message):
    with pytest.raises(ValueError, match=message):
        make_teacher("self-paced", LOW, HIGH, 1, TOY_REWARDS, **hyperparameters)


def test_the_benchmark_defaults_are_the_reference_s():
    from teacher_service.teachers import teacher_hyperparameters

    defaults = teacher_hyperparameters("self-paced")
    assert (defaults["sp_update_frequency"], defaults["sp_update_offset"]) == (100_000, 200_000)
    assert (defaults["max_kl"], defaults["zeta"], defaults["alpha_offset"]) == (0.8, 0.05, 0)
    assert (defaults["std_lower_bound"], defaults["kl_threshold"]) == (None, None)
    assert (defaults["max_context_buffer_size"], defaults["reset_contexts"]) == (1000, True)
    assert (defaults["initial_std"], defaults["target_std"]) == (0.1, 0.25)
    cg = ("cg_iterations", "cg_damping", "cg_residual_tol", "line_search_steps")
    assert tuple(defaults[k] for k in cg) == (10, 1e-2, 1e-10, 10)


def test_the_start_is_the_reference_s_random_subspace_and_the_target_the_box():
    t = make_teacher("self-paced", LOW, HIGH, 5, TOY_REWARDS)
    (gaussian,) = t.curriculum_state().gaussians
    assert np.all(np.array(gaussian.mean) >= LOW) and np.all(np.array(gaussian.mean) <= HIGH)
    np.testing.assert_allclose(np.diag(gaussian.covariance), (0.1 * np.array(HIGH)) ** 2)
    target_mean, target_chol = t.target
    np.testing.assert_allclose(target_mean, [1.5, 3.0])
    np.testing.assert_allclose(np.exp(target_chol[:2]), [0.75, 1.5])
    other = make_teacher("self-paced", LOW, HIGH, 6, TOY_REWARDS)
    assert not np.array_equal(other.mean, t.mean)


def test_std_lower_bound_keeps_the_diagonal_while_far_from_the_target():
    t = teacher(initial_mean=[0.5, 0.5], zeta=0.0, std_lower_bound=0.2, kl_threshold=0.5)
    feed(t, 400, lambda obs: np.exp(-20 * np.sum((obs - [2.0, 4.0]) ** 2, axis=1)))
    assert t.kl_to_target() > 0.5
    assert np.all(np.exp(t.chol[:2]) >= 0.2 - 1e-12)
    free = teacher(initial_mean=[0.5, 0.5], zeta=0.0)
    feed(free, 400, lambda obs: np.exp(-20 * np.sum((obs - [2.0, 4.0]) ** 2, axis=1)))
    assert np.min(np.exp(free.chol[:2])) < 0.2  # without the bound it narrows further


def test_alpha_offset_and_alpha():
    t = teacher(initial_mean=[0.1, 0.1], alpha_offset=3)
    alphas = []
    for _ in range(80):
        iterations = t.iterations
        feed(t, 1, lambda obs: np.full(len(obs), 2.0))
        if t.iterations != iterations:
            alphas.append(t.alpha)
    assert alphas[:2] == [0.0, 0.0] and all(a > 0 for a in alphas[2:])


def test_same_seed_same_curriculum_and_exact_state_round_trip():
    def values(obs):
        return 1.0 + np.sin(obs[:, 0]) * np.cos(obs[:, 1])

    first, second = teacher(seed=9), teacher(seed=9)
    a, b = feed(first, 150, values, steps=3), feed(second, 150, values, steps=3)
    np.testing.assert_array_equal(a, b)
    assert first.iterations > 10
    for split in (0, 1, 6, 7):  # mid-buffer, right after an update, at one, after one
        original = teacher(seed=9)
        feed(original, 100 + split, values, steps=3)
        saved = decode_state(encode_state(original.state_dict()))  # bytes, no pickle
        restored = teacher(seed=9)
        restored.load_state_dict(saved)
        assert encode_state(restored.state_dict()) == encode_state(original.state_dict())
        np.testing.assert_array_equal(feed(restored, 80, values, 3), feed(original, 80, values, 3))
        assert restored.curriculum_state() == original.curriculum_state()


def test_a_state_with_other_hyperparameters_or_a_broken_buffer_is_refused():
    t = teacher()
    feed(t, 30, lambda obs: np.ones(len(obs)), steps=2)
    good = t.state_dict()
    before = encode_state(good)
    other = teacher(max_kl=0.5)
    with pytest.raises(ValueError, match="hyperparameters"):
        other.load_state_dict(good)
    broken = {**good, "teacher": {**good["teacher"], "contexts": np.zeros((5, 2))}}
    with pytest.raises(ValueError, match="do not match"):
        t.load_state_dict(broken)
    assert encode_state(t.state_dict()) == before


def test_plain_update_asks_the_in_process_estimator():
    t = teacher()
    for _ in range(19):
        t.update(t.sample_task(), 0.5)
    with pytest.raises(ValueError, match="value estimator"):
        t.update(t.sample_task(), 0.5)
    asked = []
    t.set_value_estimator(lambda obs: asked.append(obs.copy()) or np.ones(len(obs)))
    task = t.sample_task()
    t.update(task, 0.5)
    assert len(asked) == 1 and asked[0].shape == (19, 2)  # the tasks are the observations
    assert t.iterations == 1 and t.episodes == 20


# -- the closed forms against torch autograd (the reference's way) ------------------------


def test_gradient_fisher_products_and_kl_match_torch_autograd():
    torch = pytest.importorskip("torch")
    from torch.distributions import MultivariateNormal, kl_divergence

    rng = np.random.default_rng(0)
    d = 3
    lower = np.tril_indices(d, -1)

    def flat():
        return np.concatenate([rng.normal(size=d) * 0.3, rng.normal(size=len(lower[0])) * 0.3])

    mean, chol, t_mean, t_chol = rng.normal(size=d), flat(), rng.normal(size=d), flat()
    contexts, values = rng.normal(size=(50, d)), rng.random(50)

    def factor(parameters):
        matrix = torch.diag(torch.exp(parameters[:d]))
        return matrix + torch.zeros((d, d), dtype=torch.float64).index_put(
            (torch.tensor(lower[0]), torch.tensor(lower[1])), parameters[d:]
        )

    def as_tensor(x):
        return torch.tensor(x, dtype=torch.float64)

    mu = as_tensor(mean).requires_grad_()
    ch = as_tensor(chol).requires_grad_()
    target = MultivariateNormal(as_tensor(t_mean), scale_tril=factor(as_tensor(t_chol)))
    old = MultivariateNormal(as_tensor(mean), scale_tril=factor(as_tensor(chol)))
    alpha = 0.37
    points = as_tensor(contexts)

    dist = MultivariateNormal(mu, scale_tril=factor(ch))
    ratio = torch.exp(dist.log_prob(points) - old.log_prob(points))
    objective = torch.mean(ratio * as_tensor(values)) - alpha * kl_divergence(dist, target)
    gradient = torch.cat([g.reshape(-1) for g in torch.autograd.grad(objective, [mu, ch])])
    cholesky, t_cholesky = sp._cholesky(chol, d), sp._cholesky(t_chol, d)
    ours = sp._log_pdf_gradient(contexts, mean, cholesky, values / len(values))
    ours -= alpha * sp._kl_gradient(mean, cholesky, t_mean, t_cholesky)
    np.testing.assert_allclose(ours, gradient.numpy(), rtol=1e-12, atol=1e-12)

    kl = kl_divergence(old, MultivariateNormal(mu, scale_tril=factor(ch)))
    grads = torch.autograd.grad(kl, [mu, ch], create_graph=True)
    p = rng.normal(size=mean.size + chol.size)
    flat_grad = torch.cat([g.reshape(-1) for g in grads])
    hvp = torch.autograd.grad(torch.sum(flat_grad * as_tensor(p)), [mu, ch])
    np.testing.assert_allclose(
        sp._fisher_vector(p, cholesky),
        torch.cat([h.reshape(-1) for h in hvp]).numpy(),
        rtol=1e-12,
        atol=1e-12,
    )
    assert math.isclose(
        sp._kl(mean, cholesky, t_mean, t_cholesky), float(kl_divergence(old, target)), rel_tol=1e-12
    )
    np.testing.assert_allclose(
        sp._log_pdf(contexts, mean, cholesky), old.log_prob(points).numpy(), rtol=1e-12
    )


def test_the_conjugate_gradient_keeps_the_reference_s_aliasing():
    """The reference's p and r are one array in its first iteration: its first new
    direction is (1 + beta) r. A textbook CG solves a 5 x 5 system exactly in 5
    iterations; this one does not, and matches a transcription of the reference."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 5))
    matrix = a @ a.T + np.eye(5)
    b = rng.normal(size=5)

    def reference(b, iterations):  # conjugate_gradient.py, with its shared buffer
        shared = b.copy()
        p = r = shared
        x = np.zeros_like(b)
        r2 = r.dot(r)
        for _ in range(iterations):
            z = matrix @ p
            v = r2 / p.dot(z)
            x += v * p
            r -= v * z
            r2_new = r.dot(r)
            p = r + (r2_new / r2) * p
            r2 = r2_new
            if r2 < 1e-10:
                break
        return x

    ours = sp._conjugate_gradient(b, lambda v: matrix @ v, 10, 1e-10)
    np.testing.assert_allclose(ours, reference(b, 10), rtol=1e-12)
    assert not np.allclose(
        sp._conjugate_gradient(b, lambda v: matrix @ v, 5, 0.0), np.linalg.solve(matrix, b)
    )


def test_the_steps_are_teachmyagent_s_in_float64():
    """Against TeachMyAgent's own SelfPacedTeacher (its tensors made float64), fed the
    same episodes and values: the same Gaussian after every update, to rounding. Needs
    the TeachMyAgent checkout (absent in CI)."""
    pytest.importorskip("torch")
    from benchmarks import self_paced_vs_teachmyagent as bench

    if not bench.mirror_available():
        pytest.skip(f"no TeachMyAgent checkout at {bench.MIRROR} (set TEACHMYAGENT_MIRROR)")
    with bench.reference_root() as root:
        gaps = bench.parity(root, "float64", episodes=300)
        float32 = bench.parity(root, "float32", episodes=100)
    assert len(gaps) >= 10 and max(gaps) < 1e-8
    assert float32[0] < 1e-5  # the reference as written: float32 rounding
