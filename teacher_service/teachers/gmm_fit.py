"""The ALP-GMM refit as a self-contained job (AGAIN appendix A, Alg. 1, line "fit GMM").

A refit needs only the last ``fit_rate`` ``[task..., alp]`` vectors and a seed, so it is
packaged as a :class:`GMMFitJob`: a small picklable value that can run in the teacher's
own process or be shipped to a worker process by the service (:mod:`teacher_service.
offload`) without sending the teacher's whole history. A *fitter* is any callable that
turns a job into the fitted :class:`ALPMixture`; teachers call theirs synchronously, so
where it runs changes nothing in the results.

Two backends run the same algorithm (ALP-GMM, Portelas et al. 2019; AGAIN appendix A):
fit full-covariance Gaussian mixtures with k = ``min_components``..``max_components``
(one EM initialisation each, seeded) and keep the one with the lowest AIC.

- ``"sklearn"``: one scikit-learn ``GaussianMixture`` per k, as the reference
  implementation did. Kept for reference-faithful runs and comparisons.
- ``"numpy"`` (the default): :func:`fit_mixtures`, the same algorithm with
  scikit-learn's defaults (k-means++ seeding and Lloyd iterations for the initial
  responsibilities, ``reg_covar`` = 1e-6, ``tol`` = 1e-3 on the mean per-sample
  log-likelihood), batched over every k at once. On a 250-row window the cost of a refit
  is dominated by per-call overhead, not arithmetic, so doing the nine fits as one set
  of array operations is several times faster. Random streams differ from
  scikit-learn's, so the two backends reach the same kind of fit, not the same numbers.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from teacher_service.teachers.gaussians import ALPMixture

__all__ = [
    "GMM_BACKENDS",
    "BatchedFit",
    "Fitter",
    "GMMFitJob",
    "fit_in_process",
    "fit_mixtures",
    "n_parameters",
]

GMM_BACKENDS = ("numpy", "sklearn")
"""The refit implementations a :class:`GMMFitJob` can run on."""

# scikit-learn's GaussianMixture / KMeans defaults, which the reference ALP-GMM used.
REG_COVAR = 1e-6
EM_TOL = 1e-3
KMEANS_MAX_ITER = 300
KMEANS_TOL = 1e-4
# Added to every component's mass so that an empty component divides by a tiny number
# instead of zero, as in scikit-learn: its weight becomes ~1e-17 and its covariance
# reg_covar * I and its mean the origin; it explains no point and stays empty.
_MASS_FLOOR = 10 * np.finfo(np.float64).eps
# Covariances that fail to factorise get their diagonal raised by reg_covar * 10**j,
# j = 1.._MAX_JITTER_STEPS, before the last resort (see _factorise).
_MAX_JITTER_STEPS = 12


def check_backend(backend: str) -> str:
    """``backend`` if it names a refit implementation, else a ValueError naming the choices."""
    if backend not in GMM_BACKENDS:
        raise ValueError(
            f"unknown GMM backend {backend!r}; choose one of: {', '.join(GMM_BACKENDS)}"
        )
    return backend


@dataclass(frozen=True)
class GMMFitJob:
    """Fit ``min_components``..``max_components`` full-covariance GMMs, keep the lowest AIC."""

    window: np.ndarray
    """The fitting window, shape (n, dim + 1): tasks with their ALP as last column."""
    seed: int
    """Seeds the single EM initialisation of every k (drawn from the teacher's RNG)."""
    min_components: int
    max_components: int
    max_iter: int
    """EM iterations per fit."""
    backend: str = "numpy"
    """``"numpy"`` (batched, the default) or ``"sklearn"`` (the reference's library)."""

    def __post_init__(self) -> None:
        check_backend(self.backend)

    def run(self) -> ALPMixture:
        if self.backend == "sklearn":
            return self._run_sklearn()
        fit = fit_mixtures(
            self.window,
            range(self.min_components, self.max_components + 1),
            seed=self.seed,
            max_iter=self.max_iter,
        )
        best = fit.best
        return ALPMixture(fit.weights[best], fit.means[best], fit.covariances[best])

    def _run_sklearn(self) -> ALPMixture:
        # Imported here: the numpy backend does not need scikit-learn at all.
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import GaussianMixture

        best: GaussianMixture | None = None
        best_aic = np.inf
        with warnings.catch_warnings():
            # A few EM iterations short of convergence are harmless; the AIC still ranks.
            warnings.simplefilter("ignore", ConvergenceWarning)
            for k in range(self.min_components, self.max_components + 1):
                gmm = GaussianMixture(
                    n_components=k,
                    covariance_type="full",
                    n_init=1,
                    max_iter=self.max_iter,
                    random_state=self.seed,
                )
                gmm.fit(self.window)
                aic = gmm.aic(self.window)
                if aic < best_aic:
                    best, best_aic = gmm, aic
        assert best is not None
        return ALPMixture(best.weights_, best.means_, best.covariances_)


Fitter = Callable[[GMMFitJob], ALPMixture]
"""Where a refit runs: in the teacher's process, or shipped elsewhere by the service."""


def fit_in_process(job: GMMFitJob) -> ALPMixture:
    """The default fitter: run the job here and now."""
    return job.run()


# --------------------------------------------------------------------------------------
# The numpy backend: every k fitted at once.
#
# Layouts. M models (one per k), C = sum(k) components in all. EM works on the *stacked*
# layout: component c belongs to model ``model_of[c]`` and each model's components are a
# contiguous run starting at ``starts[m]``, so per-model sums and maxima are segment
# reductions (np.add.reduceat / np.maximum.reduceat). k-means needs per-model argmins,
# which reduceat cannot do, so it works on a *padded* (M, k_max) layout whose missing
# components score +inf.
# --------------------------------------------------------------------------------------


def n_parameters(k: int, d: int) -> int:
    """Free parameters of a k-component full-covariance GMM in d dimensions (for AIC)."""
    return (k - 1) + k * d + k * d * (d + 1) // 2


@dataclass(frozen=True)
class BatchedFit:
    """One EM fit per k, as run together by :func:`fit_mixtures` (index i = ``ks[i]``)."""

    ks: tuple[int, ...]
    weights: tuple[np.ndarray, ...]
    """(k,) per model, summing to 1."""
    means: tuple[np.ndarray, ...]
    """(k, d) per model."""
    covariances: tuple[np.ndarray, ...]
    """(k, d, d) per model, symmetric positive definite (reg_covar included)."""
    mean_log_likelihood: np.ndarray
    """(M,) mean per-sample log-likelihood of the window under each final model."""
    aic: np.ndarray
    """(M,) Akaike information criterion: -2 * total log-likelihood + 2 * parameters."""
    n_iter: np.ndarray
    """(M,) EM iterations run."""
    converged: np.ndarray
    """(M,) whether the lower bound moved less than tol before max_iter."""
    extra_regularisation: np.ndarray
    """(M,) True where a covariance needed more than reg_covar to factorise."""

    @property
    def best(self) -> int:
        """Index of the lowest-AIC model (the smallest k on ties, like a strict ``<`` scan)."""
        return int(np.argmin(self.aic))


@dataclass(frozen=True)
class _Layout:
    """Where each model's components live in the stacked layout."""

    ks: np.ndarray  # (M,) components per model
    starts: np.ndarray  # (M,) first stacked index of each model
    model_of: np.ndarray  # (C,) model of each stacked component

    @classmethod
    def of(cls, ks: Sequence[int] | np.ndarray) -> _Layout:
        counts = np.asarray(ks, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        return cls(counts, starts, np.repeat(np.arange(counts.size), counts))

    def components_of(self, models: np.ndarray) -> np.ndarray:
        """Stacked indices of the components of ``models`` (kept in model order)."""
        return np.flatnonzero(np.isin(self.model_of, models))


def fit_mixtures(
    window: np.ndarray,
    components: Sequence[int] | range,
    seed: int,
    max_iter: int = 100,
    tol: float = EM_TOL,
    reg_covar: float = REG_COVAR,
) -> BatchedFit:
    """Fit one full-covariance GMM per k in ``components`` on ``window``, all at once.

    Each k is the algorithm of ALP-GMM's refit (Portelas et al. 2019; AGAIN appendix A,
    Alg. 1) with scikit-learn's defaults: k-means (k-means++ seeding, Lloyd iterations, one
    init) gives one-hot responsibilities, then EM with ``reg_covar`` on the covariance
    diagonals until the mean per-sample log-likelihood moves less than ``tol`` or after
    ``max_iter`` iterations. Models that converge are frozen while the others go on, and
    each k draws from its own stream (``SeedSequence([seed, k])``), so every model is what
    fitting that k alone would give: batching does not couple them.
    """
    ks = tuple(int(k) for k in components)
    if not ks or min(ks) < 1:
        raise ValueError(f"components must be positive sizes, got {ks}")
    data = _check_window(window, max(ks))
    if max_iter < 0:
        raise ValueError(f"max_iter must be >= 0 (0: the k-means initialisation), got {max_iter}")
    layout = _Layout.of(ks)
    # EM and k-means are translation-equivariant (reg_covar is added to covariances, not
    # positions), so work on centred data: it keeps the expanded quadratic forms below
    # accurate whatever the task box's offset.
    centre = data.mean(axis=0)
    x = data - centre
    labels = _kmeans(x, layout, seed)
    n, d = x.shape
    features = _features(x)
    resp = np.zeros((layout.model_of.size, n))
    resp[layout.starts[:, None] + labels, np.arange(n)] = 1.0
    params = _m_step(features, resp, layout, -centre, reg_covar)

    models = np.arange(len(ks))
    lower_bound = np.full(len(ks), -np.inf)
    n_iter = np.zeros(len(ks), dtype=np.int64)
    converged = np.zeros(len(ks), dtype=bool)
    sub, comps = layout, np.arange(layout.model_of.size)
    for iteration in range(1, max_iter + 1):
        active = models[~converged]
        if active.size == 0:
            break
        if active.size != len(sub.ks):  # the set of running models shrank
            sub = _Layout.of(layout.ks[active])
            comps = layout.components_of(active)
        log_norm, resp = _e_step(features, params.terms[comps], sub)
        new = _m_step(features, resp, sub, -centre, reg_covar)
        params.update(comps, new)
        bound = log_norm.mean(axis=1)
        converged[active] = np.abs(bound - lower_bound[active]) < tol
        lower_bound[active] = bound
        n_iter[active] = iteration

    # The score of the final parameters (sklearn's score(): one more E-step, no update).
    log_norm, _ = _e_step(features, params.terms, layout)
    mean_ll = log_norm.mean(axis=1)
    n_params = np.array([n_parameters(k, d) for k in ks])
    aic = -2.0 * mean_ll * n + 2.0 * n_params
    splits = layout.starts[1:]
    weights = np.exp(params.log_weights)
    return BatchedFit(
        ks=ks,
        weights=tuple(w / w.sum() for w in np.split(weights, splits)),
        means=tuple(np.split(params.means + centre, splits)),
        covariances=tuple(np.split(params.covariances, splits)),
        mean_log_likelihood=mean_ll,
        aic=aic,
        n_iter=n_iter,
        converged=converged,
        extra_regularisation=np.logical_or.reduceat(params.jittered, layout.starts),
    )


def _check_window(window: np.ndarray, max_k: int) -> np.ndarray:
    data = np.asarray(window, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] < 1:
        raise ValueError(f"the window must have shape (n, d), got {data.shape}")
    if data.shape[0] < max_k:
        raise ValueError(f"{data.shape[0]} points cannot seed {max_k} components")
    if not np.all(np.isfinite(data)):
        raise ValueError("the window must be finite")
    return data


# ---- k-means: the initial responsibilities -------------------------------------------


def _kmeans(x: np.ndarray, layout: _Layout, seed: int) -> np.ndarray:
    """Final k-means labels (M, n) of every model: k-means++ then Lloyd, one init each."""
    centres = _kmeans_plus_plus(x, layout.ks, seed)
    return _lloyd(x, centres, layout.ks)


def _kmeans_plus_plus(x: np.ndarray, ks: np.ndarray, seed: int) -> np.ndarray:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007) of every model, (M, k_max, d).

    As in scikit-learn: the first centre is a uniformly drawn point; each next one is the
    best (lowest total squared distance) of ``2 + int(log k)`` candidates drawn with
    probability proportional to the squared distance to the nearest chosen centre.
    """
    n, d = x.shape
    m_count, k_max = ks.size, int(ks.max())
    trials = [2 + int(math.log(k)) for k in ks]
    # Every random number a model needs, drawn up front from its own stream. Models with
    # fewer trials repeat their first one: a duplicate candidate never wins argmin.
    first = np.empty(m_count, dtype=np.int64)
    uniforms = np.zeros((m_count, max(k_max - 1, 1), max(trials)))
    for m, k in enumerate(ks):
        rng = np.random.default_rng([seed, int(k)])
        first[m] = rng.integers(n)
        draws = rng.random((int(k) - 1, trials[m]))
        uniforms[m, : k - 1, : trials[m]] = draws
        uniforms[m, : k - 1, trials[m] :] = draws[:, :1]
    centres = np.zeros((m_count, k_max, d))
    centres[:, 0] = x[first]
    closest = _squared_distances(x, centres[:, 0])  # (M, n)
    squared_norms = np.einsum("nd,nd->n", x, x)
    potential = closest.sum(axis=1)
    for j in range(1, k_max):
        part = np.flatnonzero(ks > j)
        targets = uniforms[part, j - 1] * potential[part, None]  # (P, T)
        cumulative = np.cumsum(closest[part], axis=1)  # (P, n)
        # searchsorted(cumulative, target) row by row: how many sums lie below the target.
        picks = np.minimum((cumulative[:, None, :] < targets[:, :, None]).sum(axis=2), n - 1)
        candidates = x[picks]  # (P, T, d)
        # Expanded |c - x|^2 (one matrix product), clipped: round-off may dip below 0.
        distances = (
            np.einsum("ptd,ptd->pt", candidates, candidates)[..., None]
            - 2.0 * (candidates @ x.T)
            + squared_norms
        )
        reach = np.minimum(closest[part, None, :], np.maximum(distances, 0.0))
        potentials = reach.sum(axis=2)
        best = potentials.argmin(axis=1)
        rows = np.arange(part.size)
        closest[part] = reach[rows, best]
        potential[part] = potentials[rows, best]
        centres[part, j] = candidates[rows, best]
    return centres


def _squared_distances(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    gap = centres[:, None, :] - x[None, :, :]
    return np.einsum("mnd,mnd->mn", gap, gap)


def _lloyd(x: np.ndarray, centres: np.ndarray, ks: np.ndarray) -> np.ndarray:
    """Lloyd iterations from ``centres`` (M, k_max, d); the final labels (M, n).

    scikit-learn's stopping rule: labels unchanged, or a total squared centre shift of at
    most 1e-4 times the mean per-feature variance, or 300 iterations. A model that stops
    is frozen. A cluster left empty moves to the point farthest from its centre, as in
    scikit-learn, so that no component starts EM without points when avoidable.
    """
    n = x.shape[0]
    k_max = centres.shape[1]
    missing = np.arange(k_max)[None, :] >= ks[:, None]  # (M, k_max) padding
    tol = KMEANS_TOL * float(np.mean(np.var(x, axis=0)))
    labels = np.full((ks.size, n), -1, dtype=np.int64)
    done = np.zeros(ks.size, dtype=bool)
    for _ in range(KMEANS_MAX_ITER):
        active = np.flatnonzero(~done)
        if active.size == 0:
            break
        old = centres[active]
        new_labels = _nearest(x, old, missing[active])
        one_hot = (new_labels[:, None, :] == np.arange(k_max)[None, :, None]).astype(float)
        counts = one_hot.sum(axis=2)  # (A, k_max)
        sums = one_hot @ x  # (A, k_max, d)
        new = np.where(counts[..., None] > 0, sums / np.maximum(counts, 1.0)[..., None], old)
        empty = (counts == 0) & ~missing[active]
        if empty.any():
            _relocate_empty(x, old, new, new_labels, empty)
        shift = ((new - old) ** 2).sum(axis=(1, 2))
        unchanged = np.all(new_labels == labels[active], axis=1)
        centres[active] = new
        labels[active] = new_labels
        done[active] = unchanged | (shift <= tol)
    # Labels of the final centres (they differ from the last ones when the shift test
    # stopped the run, as scikit-learn's final E-step accounts for).
    return _nearest(x, centres, missing)


def _nearest(x: np.ndarray, centres: np.ndarray, missing: np.ndarray) -> np.ndarray:
    """Index of the nearest centre of each point, per model; padding never wins."""
    # |x - c|^2 without the |x|^2 term, which is the same for every centre of a point.
    scores = np.einsum("mkd,mkd->mk", centres, centres)[..., None] - 2.0 * (centres @ x.T)
    scores[missing] = np.inf
    return scores.argmin(axis=1)


def _relocate_empty(
    x: np.ndarray, old: np.ndarray, new: np.ndarray, labels: np.ndarray, empty: np.ndarray
) -> None:
    """Move each empty cluster (in place, in ``new``) onto a far point (rare: a loop).

    The farthest points from their own centres go first, one per empty cluster.
    """
    for a in np.flatnonzero(empty.any(axis=1)):
        far = ((x - old[a, labels[a]]) ** 2).sum(axis=1)
        order = np.argsort(-far, kind="stable")
        for rank, cluster in enumerate(np.flatnonzero(empty[a])):
            new[a, cluster] = x[order[rank]]


# ---- EM over the stacked components ---------------------------------------------------


def _features(x: np.ndarray) -> np.ndarray:
    """Per point ``[vec(x x^T), x, 1]`` (n, d^2 + d + 1).

    Both EM steps become one matrix product with these: the M-step's moments are
    ``resp @ features`` and every component's log-density is ``features @ w_c`` for a
    vector w_c made of its precision (see :class:`_Params`). That replaces per-component
    loops and (C, n, d) temporaries with two small GEMMs per iteration.
    """
    n, d = x.shape
    return np.concatenate(
        [(x[:, :, None] * x[:, None, :]).reshape(n, d * d), x, np.ones((n, 1))], 1
    )


@dataclass
class _Params:
    """Stacked component parameters and the log-density terms derived from them."""

    log_weights: np.ndarray  # (C,)
    means: np.ndarray  # (C, d)
    covariances: np.ndarray  # (C, d, d), reg_covar (and any extra jitter) included
    terms: np.ndarray  # (C, d^2 + d + 1): log(w_c N(x | c)) = features(x) @ terms[c]
    jittered: np.ndarray  # (C,) whether a covariance ever needed extra regularisation

    def update(self, comps: np.ndarray, new: _Params) -> None:
        """Overwrite components ``comps`` (an active subset) with their new values."""
        self.log_weights[comps] = new.log_weights
        self.means[comps] = new.means
        self.covariances[comps] = new.covariances
        self.terms[comps] = new.terms
        self.jittered[comps] |= new.jittered


def _m_step(
    features: np.ndarray,
    resp: np.ndarray,
    layout: _Layout,
    origin: np.ndarray,
    reg_covar: float,
) -> _Params:
    """Weights, means and regularised covariances from responsibilities (C, n).

    ``origin`` is the original coordinates' origin in the centred ones (minus the centre).
    """
    d = origin.size
    moments = resp @ features  # (C, d^2 + d + 1): sum r x x^T, sum r x, sum r
    mass = moments[:, -1] + _MASS_FLOOR
    # scikit-learn's mean, sum(r x) / (sum(r) + floor), in the original coordinates:
    # the floor pulls an empty component to the origin, whose ALP of 0 keeps it from
    # ever being picked for sampling (see _MASS_FLOOR).
    means = (moments[:, d * d : d * d + d] - _MASS_FLOOR * origin) / mass[:, None]
    second = moments[:, : d * d].reshape(-1, d, d) / mass[:, None, None]
    covariances = second - means[:, :, None] * means[:, None, :]
    covariances[:, np.arange(d), np.arange(d)] += reg_covar
    log_weights = np.log(mass) - np.log(np.add.reduceat(mass, layout.starts))[layout.model_of]
    covariances, cholesky, jittered = _factorise(covariances, reg_covar)
    terms = _log_density_terms(log_weights, means, cholesky)
    return _Params(log_weights, means, covariances, terms, jittered)


def _factorise(
    covariances: np.ndarray, reg_covar: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cholesky factors of every covariance, regularising further where one fails.

    scikit-learn raises when a covariance is not positive definite after reg_covar ("ill-
    defined empirical covariance"): a whole refit, and the teacher, would fail. Here only
    the failing covariance gets more ridge, ``reg_covar * 10**j * max(1, mean variance)``
    for growing j, and as a last resort becomes diagonal. Returns the covariances actually
    used, their factors, and which ones were changed.
    """
    jittered = np.zeros(covariances.shape[0], dtype=bool)
    try:
        return covariances, np.linalg.cholesky(covariances), jittered
    except np.linalg.LinAlgError:
        pass
    covariances = covariances.copy()
    factors = np.empty_like(covariances)
    d = covariances.shape[-1]
    eye = np.eye(d)
    for c, cov in enumerate(covariances):
        try:
            factors[c] = np.linalg.cholesky(cov)
            continue
        except np.linalg.LinAlgError:
            jittered[c] = True
        cov = 0.5 * (cov + cov.T)
        scale = max(1.0, float(np.abs(np.diag(cov)).mean()))
        for step in range(1, _MAX_JITTER_STEPS + 1):
            candidate = cov + reg_covar * 10.0**step * scale * eye
            try:
                factors[c] = np.linalg.cholesky(candidate)
                covariances[c] = candidate
                break
            except np.linalg.LinAlgError:
                continue
        else:
            candidate = np.diag(np.abs(np.diag(cov)) + reg_covar * scale)
            factors[c] = np.linalg.cholesky(candidate)
            covariances[c] = candidate
    return covariances, factors, jittered


def _log_density_terms(
    log_weights: np.ndarray, means: np.ndarray, cholesky: np.ndarray
) -> np.ndarray:
    """Per component, w_c with ``features(x) @ w_c = log w_c + log N(x | mean_c, cov_c)``.

    log N = -(d log 2 pi + log det cov + (x - mu)^T P (x - mu)) / 2 with P the precision;
    expanding the quadratic gives ``-x^T P x / 2 + (P mu)^T x - mu^T P mu / 2``.
    """
    c_count, d = means.shape
    inverse = np.linalg.inv(cholesky)  # L^-1, so P = L^-T L^-1
    precision = np.swapaxes(inverse, 1, 2) @ inverse
    half_log_det = np.log(np.diagonal(cholesky, axis1=1, axis2=2)).sum(axis=1)
    p_mu = np.einsum("cij,cj->ci", precision, means)
    terms = np.empty((c_count, d * d + d + 1))
    terms[:, : d * d] = -0.5 * precision.reshape(c_count, d * d)
    terms[:, d * d : d * d + d] = p_mu
    terms[:, -1] = (
        log_weights
        - half_log_det
        - 0.5 * np.einsum("ci,ci->c", means, p_mu)
        - 0.5 * d * math.log(2.0 * math.pi)
    )
    return terms


def _e_step(
    features: np.ndarray, terms: np.ndarray, layout: _Layout
) -> tuple[np.ndarray, np.ndarray]:
    """Per-model log-likelihood of each point (M, n) and responsibilities (C, n)."""
    weighted = terms @ features.T  # (C, n): log w_c N(x_i | c)
    # Per-model log-sum-exp over its segment of components.
    peak = np.maximum.reduceat(weighted, layout.starts, axis=0)  # (M, n)
    scaled = np.exp(weighted - peak[layout.model_of])
    total = np.add.reduceat(scaled, layout.starts, axis=0)
    log_norm = peak + np.log(total)
    return log_norm, scaled / total[layout.model_of]
