"""The ALP-GMM refit's two backends (AGAIN appendix A, Alg. 1; ALP-GMM 2019).

The numpy backend (:func:`fit_mixtures`) must run scikit-learn's algorithm with
scikit-learn's random stream: these tests compare it with scikit-learn on real
computations, step by step (k-means++ from the same seed, Lloyd from the same centres,
EM from the same initial parameters) and whole refits from the same seed.
"""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest
from sklearn.cluster import KMeans, kmeans_plusplus
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from student_worker.toy import ToyStudent
from teacher_service.teachers import ALPGMMTeacher, gmm_fit, make_teacher
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.gmm_fit import GMMFitJob, fit_mixtures, n_parameters
from tests.teacher_service.conftest import HIGH, LOW, TOY_REWARDS, drive

KS = range(2, 11)


def _separated(seed: int = 0) -> np.ndarray:
    """250 points in 3-D around 4 far-apart centres (true k = 4)."""
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 4.0]])
    return centres[np.arange(250) % 4] + rng.normal(0.0, 0.1, (250, 3))


def _uniform_tasks(dim: int, alp: np.ndarray | None = None, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tasks = rng.uniform(0.0, 1.0, (250, dim))
    return np.column_stack([tasks, rng.exponential(0.1, 250) if alp is None else alp])


@pytest.fixture(scope="module")
def alp_gmm_window() -> np.ndarray:
    """A real refit window: the last 250 [task, alp] of an ALP-GMM run on the toy student."""
    teacher = make_teacher("alp-gmm", LOW, HIGH, seed=11, reward_range=TOY_REWARDS)
    assert isinstance(teacher, ALPGMMTeacher)
    drive(teacher, ToyStudent(LOW, HIGH, seed=0), 1500)
    return np.column_stack([teacher.history.tasks[-250:], teacher.history.alps[-250:]])


def _windows(alp_gmm_window: np.ndarray) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {
        "separated": _separated(),
        "alp-gmm": alp_gmm_window,
        # Early in a run every ALP is 0: the last column is constant.
        "constant-alp": _uniform_tasks(2, alp=np.zeros(250)),
        # 25 distinct points, each ten times.
        "duplicated": np.repeat(_uniform_tasks(2, seed=4)[:25], 10, axis=0),
        "one-point": np.ones((250, 3)),
        "2-d": rng.normal(size=(250, 2)),
        "5-d-tasks": _uniform_tasks(5),
    }


WINDOW_NAMES = (
    "separated",
    "alp-gmm",
    "constant-alp",
    "duplicated",
    "one-point",
    "2-d",
    "5-d-tasks",
)


@pytest.fixture(params=WINDOW_NAMES)
def window(request, alp_gmm_window) -> np.ndarray:
    return _windows(alp_gmm_window)[request.param]


def _sklearn_fits(window: np.ndarray, seed: int) -> list[GaussianMixture]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return [
            GaussianMixture(k, covariance_type="full", random_state=seed).fit(window) for k in KS
        ]


def _assert_valid_mixture(weights: np.ndarray, means: np.ndarray, covariances: np.ndarray):
    k, d = means.shape
    assert weights.shape == (k,) and covariances.shape == (k, d, d)
    assert np.all(np.isfinite(weights)) and np.all(np.isfinite(means))
    assert np.all(np.isfinite(covariances))
    assert np.all(weights > 0) and weights.sum() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(covariances, np.swapaxes(covariances, 1, 2), rtol=0, atol=1e-12)
    # Positive definite: what consumers need is that Cholesky succeeds (an eigenvalue
    # solver's round-off, ~eps * the largest eigenvalue, can blur the smallest one).
    np.linalg.cholesky(covariances)


# ---- every window ---------------------------------------------------------------------


def test_same_seed_gives_identical_arrays(window):
    first, second = fit_mixtures(window, KS, seed=7), fit_mixtures(window, KS, seed=7)
    for field in ("weights", "means", "covariances"):
        for a, b in zip(getattr(first, field), getattr(second, field), strict=True):
            assert np.array_equal(a, b)
    assert np.array_equal(first.aic, second.aic)
    assert np.array_equal(first.n_iter, second.n_iter)
    job = GMMFitJob(window, 7, 2, 10, 100)
    one, two = job.run(), pickle.loads(pickle.dumps(job)).run()
    assert np.array_equal(one.means, two.means) and np.array_equal(one.weights, two.weights)


def test_every_model_is_a_valid_mixture(window):
    fit = fit_mixtures(window, KS, seed=1)
    assert fit.ks == tuple(KS)
    for weights, means, covariances in zip(fit.weights, fit.means, fit.covariances, strict=True):
        _assert_valid_mixture(weights, means, covariances)
    assert np.all(np.isfinite(fit.mean_log_likelihood)) and np.all(np.isfinite(fit.aic))
    mixture = GMMFitJob(window, 1, 2, 10, 100).run()
    assert isinstance(mixture, ALPMixture)
    _assert_valid_mixture(mixture.weights, mixture.means, mixture.covariances)


def test_batched_models_equal_fitting_each_k_alone(window):
    batched = fit_mixtures(window, KS, seed=5)
    for i, k in enumerate(KS):
        alone = fit_mixtures(window, [k], seed=5)
        assert alone.n_iter[0] == batched.n_iter[i]
        for field in ("weights", "means", "covariances"):
            np.testing.assert_allclose(
                getattr(alone, field)[0], getattr(batched, field)[i], rtol=1e-9, atol=1e-12
            )
        # Only round-off differs: BLAS may order a product's sums by matrix size.
        assert alone.aic[0] == pytest.approx(batched.aic[i], rel=1e-9)


# ---- the algorithm is scikit-learn's ----------------------------------------------------


def test_score_and_aic_match_sklearn_on_the_same_parameters(alp_gmm_window):
    window = alp_gmm_window
    fit = fit_mixtures(window, KS, seed=2)
    for i, k in enumerate(KS):
        gmm = GaussianMixture(k, covariance_type="full")
        gmm.weights_, gmm.means_, gmm.covariances_ = (
            fit.weights[i],
            fit.means[i],
            fit.covariances[i],
        )
        gmm.precisions_cholesky_ = np.linalg.inv(np.linalg.cholesky(fit.covariances[i])).transpose(
            0, 2, 1
        )
        assert fit.mean_log_likelihood[i] == pytest.approx(gmm.score(window), rel=1e-9)
        assert fit.aic[i] == pytest.approx(gmm.aic(window), rel=1e-9)
        assert n_parameters(k, window.shape[1]) == gmm._n_parameters()


@pytest.mark.parametrize("name", ["alp-gmm", "5-d-tasks", "constant-alp", "one-point"])
def test_lloyd_from_the_same_centres_gives_sklearns_labels(name, alp_gmm_window):
    window = _windows(alp_gmm_window)[name]
    x = window - window.mean(axis=0)
    for k in (2, 5, 10):
        ks = np.array([k])
        centres = gmm_fit._kmeans_plus_plus(x, ks, seed=3)
        # k-means++ picks k data points (distinct ones where the window has them).
        assert len({tuple(c) for c in centres[0]}) == min(k, len({tuple(p) for p in x}))
        assert all(np.any(np.all(x == c, axis=1)) for c in centres[0])
        ours = gmm_fit._lloyd(x, centres.copy(), ks)[0]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)  # one-point: 1 cluster
            theirs = KMeans(k, init=centres[0], n_init=1).fit(x).labels_
        assert np.array_equal(ours, theirs)


@pytest.mark.parametrize("far", [1, 2])
def test_lloyd_reseeds_empty_clusters_like_sklearn(far, alp_gmm_window):
    """Centres far from every point are empty after the first assignment. scikit-learn
    moves each onto one of the points farthest from their centres *and takes that point
    out of its old cluster*; the earlier release left it in both, so the first step's
    centres differed."""
    x = alp_gmm_window - alp_gmm_window.mean(axis=0)
    rng = np.random.default_rng(0)
    init = np.concatenate([x[rng.choice(len(x), 5, replace=False)], np.full((far, 3), 50.0)])
    init[-1] *= -1
    ks = np.array([len(init)])
    for max_iter in (1, 2, 300):
        ours = init[None].copy()
        labels = gmm_fit._lloyd(x, ours, ks, max_iter=max_iter)[0]
        theirs = KMeans(len(init), init=init, n_init=1, max_iter=max_iter).fit(x)
        np.testing.assert_allclose(ours[0], theirs.cluster_centers_, rtol=1e-9, atol=1e-12)
        assert np.array_equal(labels, theirs.labels_)


@pytest.mark.parametrize("name", ["alp-gmm", "separated", "5-d-tasks", "constant-alp"])
def test_em_from_the_same_start_follows_sklearn(name, alp_gmm_window):
    """From the same initial parameters the two EMs take the same steps and stop together."""
    window = _windows(alp_gmm_window)[name]
    for k in (2, 4, 7, 10):
        start = fit_mixtures(window, [k], seed=4, max_iter=0)
        ours = fit_mixtures(window, [k], seed=4)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            theirs = GaussianMixture(
                k,
                covariance_type="full",
                weights_init=start.weights[0],
                means_init=start.means[0],
                precisions_init=np.linalg.inv(start.covariances[0]),
            ).fit(window)
        assert ours.n_iter[0] == theirs.n_iter_
        np.testing.assert_allclose(ours.weights[0], theirs.weights_, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(ours.means[0], theirs.means_, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(ours.covariances[0], theirs.covariances_, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("name", ["alp-gmm", "5-d-tasks", "constant-alp", "duplicated"])
def test_kmeans_plus_plus_draws_sklearns_centres_from_the_same_seed(name, alp_gmm_window):
    """Every k seeds from its own RandomState(seed), in scikit-learn's order of draws.

    The earlier release drew from an independent stream per k, so from one seed the two
    backends started from different centres (and the nine k of a refit shared nothing).
    """
    window = _windows(alp_gmm_window)[name]
    x = window - window.mean(axis=0)  # KMeans.fit seeds on the centred data
    ks = np.array(list(KS))
    for seed in (0, 7, 2**32 - 1):
        ours = gmm_fit._kmeans_plus_plus(x, ks, seed)
        for m, k in enumerate(ks):
            theirs, _ = kmeans_plusplus(x, int(k), random_state=np.random.RandomState(seed))
            np.testing.assert_array_equal(ours[m, :k], theirs)
        # One stream per k from the same seed: every k starts from the same point.
        assert all(np.array_equal(ours[m, 0], ours[0, 0]) for m in range(ks.size))


@pytest.mark.parametrize("name", ["alp-gmm", "separated", "5-d-tasks", "constant-alp"])
def test_whole_refit_equals_sklearns_from_the_same_seed(name, alp_gmm_window):
    """GaussianMixture(k, random_state=seed).fit for every k: same parameters (round-off
    aside), same EM iterations, same AIC, so the same kept k."""
    window = _windows(alp_gmm_window)[name]
    for seed in (0, 3):
        fit = fit_mixtures(window, KS, seed)
        gmms = _sklearn_fits(window, seed)
        for i, gmm in enumerate(gmms):
            assert fit.n_iter[i] == gmm.n_iter_
            np.testing.assert_allclose(fit.weights[i], gmm.weights_, rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(fit.means[i], gmm.means_, rtol=1e-6, atol=1e-8)
            np.testing.assert_allclose(fit.covariances[i], gmm.covariances_, rtol=1e-5, atol=1e-9)
            assert fit.aic[i] == pytest.approx(gmm.aic(window), rel=1e-7, abs=1e-6)
        assert fit.ks[fit.best] == min(gmms, key=lambda g: g.aic(window)).n_components


def test_refits_keep_sklearns_k_on_real_windows_over_seeds(alp_gmm_window):
    """The kept mixture is scikit-learn's on every one of 20 seeds of a real window
    (with independent streams per k the two agreed on about a third of the windows of
    a toy run, and the numpy fits had systematically lower AICs: docs/gmm-backends.md)."""
    window = alp_gmm_window
    for seed in range(20):
        ours = GMMFitJob(window, seed, 2, 10, 100).run()
        theirs = GMMFitJob(window, seed, 2, 10, 100, backend="sklearn").run()
        assert ours.size == theirs.size
        np.testing.assert_allclose(ours.means, theirs.means, rtol=1e-6, atol=1e-8)


def test_both_backends_mostly_select_the_true_k_on_separated_clusters():
    """Three tight, far-apart clusters: the lowest AIC is the true k = 3.

    Not on every seed: AIC itself overfits Gaussian clusters now and then (a split of one
    cluster gains more likelihood than its parameters cost); scikit-learn does it too, so
    the test asks for the true k on at least 8 of 10 seeds from each backend.
    """
    centres = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    hits = {"numpy": 0, "sklearn": 0}
    for seed in range(10):
        rng = np.random.default_rng(seed)
        window = centres[np.arange(250) % 3] + rng.normal(0.0, 0.1, (250, 2))
        for backend in hits:
            hits[backend] += GMMFitJob(window, seed, 2, 10, 100, backend=backend).run().size == 3
    assert min(hits.values()) >= 8, hits


# ---- degenerate windows ------------------------------------------------------------------


def test_constant_alp_column_gets_reg_covar_variance():
    fit = fit_mixtures(_uniform_tasks(2, alp=np.zeros(250)), KS, seed=0)
    for means, covariances in zip(fit.means, fit.covariances, strict=True):
        np.testing.assert_allclose(means[:, -1], 0.0, atol=1e-12)
        np.testing.assert_allclose(covariances[:, -1, -1], gmm_fit.REG_COVAR, rtol=1e-6)
    assert not fit.extra_regularisation.any()


def test_empty_and_nearly_empty_components_get_sklearns_parameters():
    """With no (or next to no) responsibility, scikit-learn's M-step puts a component's
    mean at the origin of the data's coordinates (its ALP, 0, keeps it from being
    sampled) and its covariance at reg_covar I. The earlier release put an empty
    component at twice the window's mean (a positive ALP: sampled, and a niche of the
    prior when above delta_LP) with a covariance that needed extra ridge."""
    from sklearn.mixture._gaussian_mixture import _estimate_gaussian_parameters

    rng = np.random.default_rng(2)
    window = rng.uniform(0.0, 1.0, (40, 3)) + np.array([1.0, 4.0, 0.3])
    resp = np.zeros((40, 4))
    resp[:20, 0] = 1.0
    resp[20:, 1] = 1.0
    resp[:, 2] = 0.0  # empty
    resp[:, 3] = 1e-17  # nearly empty: its mass is below scikit-learn's floor
    resp /= resp.sum(axis=1, keepdims=True)
    centre = window.mean(axis=0)
    x = window - centre
    params = gmm_fit._m_step(
        gmm_fit._features(x), resp.T, gmm_fit._Layout.of([4]), -centre, gmm_fit.REG_COVAR
    )
    nk, means, covariances = _estimate_gaussian_parameters(window, resp, gmm_fit.REG_COVAR, "full")
    np.testing.assert_allclose(params.means + centre, means, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(params.covariances, covariances, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(np.exp(params.log_weights), nk / nk.sum(), rtol=1e-9)
    np.testing.assert_allclose(params.means[2] + centre, 0.0, atol=1e-12)
    np.testing.assert_allclose(params.covariances[2], gmm_fit.REG_COVAR * np.eye(3))
    assert not params.jittered.any()


def test_ill_conditioned_window_is_regularised_where_sklearn_raises():
    t = np.random.default_rng(1).uniform(0, 1e7, 250)
    window = np.column_stack([t, 2 * t, np.zeros(250)])  # collinear, huge scale
    with pytest.raises(ValueError, match="ill-defined empirical covariance"):
        GMMFitJob(window, 0, 2, 10, 100, backend="sklearn").run()
    fit = fit_mixtures(window, KS, seed=0)
    assert fit.extra_regularisation.any()
    for weights, means, covariances in zip(fit.weights, fit.means, fit.covariances, strict=True):
        _assert_valid_mixture(weights, means, covariances)
    GMMFitJob(window, 0, 2, 10, 100).run()


def test_bad_inputs_are_refused_with_their_reason():
    window = _separated()
    with pytest.raises(
        ValueError, match="unknown GMM backend 'torch'; choose one of: numpy, sklearn"
    ):
        GMMFitJob(window, 0, 2, 10, 100, backend="torch")
    with pytest.raises(ValueError, match="cannot seed 10 components"):
        fit_mixtures(window[:9], KS, seed=0)
    with pytest.raises(ValueError, match="finite"):
        fit_mixtures(np.full((250, 3), np.nan), KS, seed=0)
    with pytest.raises(ValueError, match="unknown GMM backend"):
        make_teacher("alp-gmm", LOW, HIGH, 1, TOY_REWARDS, gmm_backend="scipy")


# ---- teachers ------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "sklearn"])
def test_alp_gmm_runs_end_to_end_with_each_backend(backend):
    teacher = make_teacher("alp-gmm", LOW, HIGH, 3, TOY_REWARDS, gmm_backend=backend)
    assert isinstance(teacher, ALPGMMTeacher)
    assert teacher.hyperparameters()["gmm_backend"] == backend
    drive(teacher, ToyStudent(LOW, HIGH, seed=0), 1000)
    assert teacher.fit_count == 4
    assert all(2 <= mixture.size <= 10 for _, mixture in teacher.fits)
    state = teacher.state_dict()
    twin = make_teacher("alp-gmm", LOW, HIGH, 3, TOY_REWARDS, gmm_backend=backend)
    twin.load_state_dict(state)
    assert np.array_equal(twin.sample_task(), teacher.sample_task())
    other = "sklearn" if backend == "numpy" else "numpy"
    stranger = make_teacher("alp-gmm", LOW, HIGH, 3, TOY_REWARDS, gmm_backend=other)
    with pytest.raises(ValueError, match="hyperparameters"):
        stranger.load_state_dict(state)


def test_again_passes_the_backend_to_its_live_alp_gmm(prior):
    teacher = make_teacher("again-r", LOW, HIGH, 5, TOY_REWARDS, prior=prior, gmm_backend="sklearn")
    assert teacher.alp_gmm.gmm_backend == "sklearn"  # type: ignore[attr-defined]
    assert teacher.hyperparameters()["alp_gmm"]["gmm_backend"] == "sklearn"
    drive(teacher, ToyStudent(LOW, HIGH, seed=0), 250)
    assert teacher.alp_gmm.fit_count == 1  # type: ignore[attr-defined]


def test_again_seeds_its_live_refits_and_restores_older_states_as_they_were(prior):
    """AGAIN's live ALP-GMM seeds every refit with its own seed; an AGAIN state of the
    earlier release (no fit_seed in its live teacher) restores to per-refit seeds drawn
    from the live teacher's RNG, so it goes on as it was created."""
    teacher = make_teacher("again-r", LOW, HIGH, 5, TOY_REWARDS, prior=prior)
    live = teacher.alp_gmm  # type: ignore[attr-defined]
    drive(teacher, ToyStudent(LOW, HIGH, seed=0), 250)
    assert live.fit_count == 1 and live.fit_seed == live.seed % 2**32
    state = teacher.state_dict()
    assert state["teacher"]["alp_gmm"]["teacher"]["fit_seed"] == live.fit_seed
    del state["teacher"]["alp_gmm"]["teacher"]["fit_seed"]
    restored = make_teacher("again-r", LOW, HIGH, 5, TOY_REWARDS, prior=prior)
    restored.load_state_dict(state)
    restored_live = restored.alp_gmm  # type: ignore[attr-defined]
    assert restored_live.fit_seed is None
    jobs: list[GMMFitJob] = []
    restored.use_fitter(lambda job: jobs.append(job) or job.run())
    expected_seed = int(copy.deepcopy(restored_live._rng).integers(2**31 - 1))
    drive(restored, ToyStudent(LOW, HIGH, seed=0), 250)
    assert [(job.seed, job.legacy) for job in jobs] == [(expected_seed, True)]


def test_one_shared_seeding_stream_draws_what_one_stream_per_model_draws() -> None:
    """Every model's RandomState(seed) makes the same calls, so one stream serves them
    all: the first centre and each model's uniforms are what a stream of its own drew
    (scikit-learn's per-k ``choice`` then ``uniform(size=(k - 1, trials))``)."""
    from teacher_service.teachers.gmm_fit import _seeding_draws

    ks = np.arange(1, 12)
    trials = [2 + int(np.log(k)) for k in ks]
    for seed, n in [(0, 250), (12345, 40), (2**32 - 1, 11)]:
        first, uniforms = _seeding_draws(n, ks, trials, seed, legacy=False)
        for m, k in enumerate(ks):
            own = np.random.RandomState(seed)
            assert first[m] == own.choice(n, p=np.ones(n) / n)
            draws = own.uniform(size=(k - 1, trials[m]))
            assert np.array_equal(uniforms[m, : k - 1, : trials[m]], draws)


def test_the_e_step_peak_is_the_segment_maximum_bit_for_bit() -> None:
    from teacher_service.teachers.gmm_fit import _e_step, _Layout

    rng = np.random.default_rng(3)
    layout = _Layout.of(range(2, 11))
    for _ in range(20):
        features = rng.normal(size=(250, 13))
        terms = rng.normal(size=(layout.model_of.size, 13))
        log_norm, resp = _e_step(features, terms, layout)
        weighted = terms @ features.T
        peak = np.maximum.reduceat(weighted, layout.starts, axis=0)
        scaled = np.exp(weighted - peak[layout.model_of])
        total = np.add.reduceat(scaled, layout.starts, axis=0)
        assert np.array_equal(log_norm, peak + np.log(total))
        assert np.array_equal(resp, scaled / total[layout.model_of])
