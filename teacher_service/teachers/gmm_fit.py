"""The ALP-GMM refit as a self-contained job (AGAIN appendix A, Alg. 1, line "fit GMM").

A refit needs only the last ``fit_rate`` ``[task..., alp]`` vectors and a seed, so it is
packaged as a :class:`GMMFitJob`: a small picklable value that can run in the teacher's
own process or be shipped to a worker process by the service (:mod:`teacher_service.
offload`) without sending the teacher's whole history. A *fitter* is any callable that
turns a job into the fitted :class:`ALPMixture`; teachers call theirs synchronously, so
where it runs changes nothing in the results.

Two backends run the same algorithm (ALP-GMM, Portelas et al. 2019; AGAIN appendix A):
fit full-covariance Gaussian mixtures with k = ``min_components``..``max_components``
(one EM initialisation each) and keep the one with the lowest AIC.

- ``"sklearn"``: one scikit-learn ``GaussianMixture(random_state=seed)`` per k, as the
  reference implementation did.
- ``"numpy"`` (the default): :func:`fit_mixtures`, the same computation batched over
  every k at once. On a 250-row window the cost of a refit is dominated by per-call
  overhead, not arithmetic, so doing the nine fits as one set of array operations is
  several times faster.

The numpy backend reproduces scikit-learn's fit, random stream included: every k draws
its k-means++ seeding from its own ``numpy.random.RandomState(seed)``, in scikit-learn's
order, so from one seed both backends start every k from the same centres and take the
same EM steps (they differ by floating-point round-off only). That matters beyond
reproducibility: with one stream per k, the nine fits of a refit share their first
centre and their first candidates; with nine independent streams (what this backend did
before) the lowest AIC is a minimum over nine independent draws, which lands lower and
picks other mixtures, so the distribution of fits, and of everything the teachers
derive from them, was not scikit-learn's (docs/gmm-backends.md has the measurements).

``legacy=True`` runs the numpy backend of the earlier release (a ``SeedSequence([seed,
k])`` stream per k, its empty-cluster and empty-component arithmetic), bit for bit; only
teachers restored from states of that release use it, so that they continue exactly.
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
# instead of zero, as in scikit-learn: its weight becomes ~1e-17, its mean the origin and
# its covariance reg_covar * I; it explains no point and stays empty.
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
    """The ``random_state`` of every k's fit, 0 <= seed < 2**32. ALP-GMM passes the same
    seed at every refit, as the reference did (see :mod:`alp_gmm`)."""
    min_components: int
    max_components: int
    max_iter: int
    """EM iterations per fit."""
    backend: str = "numpy"
    """``"numpy"`` (batched, the default) or ``"sklearn"`` (the reference's library)."""
    legacy: bool = False
    """Run the earlier release's numpy backend (see the module docstring); teachers
    restored from that release's states set it. The sklearn backend ignores it."""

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
            legacy=self.legacy,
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
    present: np.ndarray  # (M, k_max): True at the components a model has, row by row

    @classmethod
    def of(cls, ks: Sequence[int] | np.ndarray) -> _Layout:
        counts = np.asarray(ks, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        present = np.arange(int(counts.max()))[None, :] < counts[:, None]
        return cls(counts, starts, np.repeat(np.arange(counts.size), counts), present)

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
    legacy: bool = False,
) -> BatchedFit:
    """Fit one full-covariance GMM per k in ``components`` on ``window``, all at once.

    Each k is the algorithm of ALP-GMM's refit (Portelas et al. 2019; AGAIN appendix A,
    Alg. 1) as scikit-learn's ``GaussianMixture(k, random_state=seed).fit(window)`` runs
    it: k-means (greedy k-means++ seeding, Lloyd iterations, one init) gives one-hot
    responsibilities, then EM with ``reg_covar`` on the covariance diagonals until the
    mean per-sample log-likelihood moves less than ``tol`` or after ``max_iter``
    iterations; the result is the last M-step's parameters (one init, so scikit-learn's
    "best of n_init" is that one, converged or not). Every k seeds from its own
    ``RandomState(seed)``, as scikit-learn does, so each model is what fitting that k
    alone would give (batching couples nothing) and what scikit-learn gives up to
    round-off. Models that converge are frozen while the others go on. ``legacy``: the
    earlier release's arithmetic and streams (see the module docstring).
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
    labels = _kmeans(x, layout, seed, legacy)
    n, d = x.shape
    features = _features(x)
    resp = np.zeros((layout.model_of.size, n))
    resp[layout.starts[:, None] + labels, np.arange(n)] = 1.0
    # scikit-learn's initial weights are the masses / n (its _initialize), not / their sum.
    params = _m_step(
        features, resp, layout, -centre, reg_covar, legacy, total=None if legacy else n
    )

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
        new = _m_step(features, resp, sub, -centre, reg_covar, legacy)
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


def _kmeans(x: np.ndarray, layout: _Layout, seed: int, legacy: bool = False) -> np.ndarray:
    """Final k-means labels (M, n) of every model: k-means++ then Lloyd, one init each."""
    centres = _kmeans_plus_plus(x, layout.ks, seed, legacy)
    return _lloyd(x, centres, layout.ks, legacy)


def _seeding_draws(
    n: int, ks: np.ndarray, trials: list[int], seed: int, legacy: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Every random number the k-means++ seeding of each model uses, drawn up front.

    Returns the index of each model's first centre (M,) and the uniforms of its later
    steps (M, k_max - 1, max trials). scikit-learn (``_kmeans_plusplus``, called by
    ``GaussianMixture._initialize_parameters`` through ``KMeans(n_init=1)`` with the
    mixture's ``RandomState(random_state)``) draws the first centre with
    ``choice(n, p=weights / weights.sum())`` and then ``uniform(size=trials)`` per step;
    each model here repeats those calls on a ``RandomState(seed)`` of its own, so its
    draws are scikit-learn's. (One ``uniform`` call of (k - 1) x trials values yields the
    same numbers as k - 1 calls of ``trials``.) Models with fewer trials repeat their
    first one in the padding: a duplicate candidate never wins the argmin.
    """
    m_count, k_max = ks.size, int(ks.max())
    first = np.empty(m_count, dtype=np.int64)
    uniforms = np.zeros((m_count, max(k_max - 1, 1), max(trials)))
    sizes = [(int(k) - 1) * t for k, t in zip(ks, trials, strict=True)]
    if not legacy:
        # Every model's RandomState(seed) makes the same calls in the same order, so
        # their streams are one: the same first centre, then each model's uniforms are
        # the first (k - 1) x trials numbers of one uniform draw (what a draw of that
        # size would give). One stream instead of one per model: the same numbers.
        state = np.random.RandomState(seed)
        first[:] = state.choice(n, p=np.ones(n) / n)
        shared = state.uniform(size=max(sizes))
    for m, k in enumerate(ks):
        if legacy:
            stream = np.random.default_rng([seed, int(k)])
            first[m] = stream.integers(n)
            draws = stream.random((int(k) - 1, trials[m]))
        else:
            draws = shared[: sizes[m]].reshape(int(k) - 1, trials[m])
        uniforms[m, : k - 1, : trials[m]] = draws
        uniforms[m, : k - 1, trials[m] :] = draws[:, :1]
    return first, uniforms


def _kmeans_plus_plus(x: np.ndarray, ks: np.ndarray, seed: int, legacy: bool = False) -> np.ndarray:
    """Greedy k-means++ seeding (Arthur & Vassilvitskii 2007) of every model, (M, k_max, d).

    As in scikit-learn: the first centre is a uniformly drawn point; each next one is the
    best (lowest total squared distance to the nearest centre) of ``2 + int(log k)``
    candidates drawn with probability proportional to the squared distance to the
    nearest chosen centre. Squared distances are expanded as scikit-learn's
    ``_euclidean_distances`` does (``|c|^2 - 2 c.x + |x|^2``, clipped at 0).
    """
    n, d = x.shape
    m_count, k_max = ks.size, int(ks.max())
    trials = [2 + int(math.log(k)) for k in ks]
    first, uniforms = _seeding_draws(n, ks, trials, seed, legacy)
    centres = np.zeros((m_count, k_max, d))
    centres[:, 0] = x[first]
    squared_norms = np.einsum("nd,nd->n", x, x)
    if legacy:
        closest = _squared_distances(x, centres[:, 0])  # (M, n)
    else:
        closest = _expanded_distances(centres[:, None, 0], x, squared_norms)[:, 0]
    potential = closest.sum(axis=1)
    for j in range(1, k_max):
        part = np.flatnonzero(ks > j)
        targets = uniforms[part, j - 1] * potential[part, None]  # (P, T)
        cumulative = np.cumsum(closest[part], axis=1)  # (P, n)
        # searchsorted(cumulative, target) row by row: how many sums lie below the target.
        picks = np.minimum((cumulative[:, None, :] < targets[:, :, None]).sum(axis=2), n - 1)
        candidates = x[picks]  # (P, T, d)
        distances = _expanded_distances(candidates, x, squared_norms)
        reach = np.minimum(closest[part, None, :], distances)
        potentials = reach.sum(axis=2)
        best = potentials.argmin(axis=1)
        rows = np.arange(part.size)
        closest[part] = reach[rows, best]
        potential[part] = potentials[rows, best]
        centres[part, j] = candidates[rows, best]
    return centres


def _expanded_distances(
    candidates: np.ndarray, x: np.ndarray, squared_norms: np.ndarray
) -> np.ndarray:
    """|c - x|^2 of candidates (P, T, d) to every point (P, T, n), as one matrix product.

    Clipped at 0: round-off may dip below it.
    """
    distances = (
        np.einsum("ptd,ptd->pt", candidates, candidates)[..., None]
        - 2.0 * (candidates @ x.T)
        + squared_norms
    )
    return np.maximum(distances, 0.0)


def _squared_distances(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    gap = centres[:, None, :] - x[None, :, :]
    return np.einsum("mnd,mnd->mn", gap, gap)


def _lloyd(
    x: np.ndarray,
    centres: np.ndarray,
    ks: np.ndarray,
    legacy: bool = False,
    max_iter: int = KMEANS_MAX_ITER,
) -> np.ndarray:
    """Lloyd iterations from ``centres`` (M, k_max, d); the final labels (M, n).

    scikit-learn's stopping rule: labels unchanged, or a total squared centre shift of at
    most 1e-4 times the mean per-feature variance, or 300 iterations. A model that stops
    is frozen. A cluster left empty is re-seeded on a point far from its centre, as in
    scikit-learn (see :func:`_relocate_like_sklearn`), so that no component starts EM
    without points when avoidable. ``centres`` ends holding the final centres.
    """
    n = x.shape[0]
    k_max = centres.shape[1]
    missing = np.arange(k_max)[None, :] >= ks[:, None]  # (M, k_max) padding
    tol = KMEANS_TOL * float(np.mean(np.var(x, axis=0)))
    labels = np.full((ks.size, n), -1, dtype=np.int64)
    done = np.zeros(ks.size, dtype=bool)
    for _ in range(max_iter):
        active = np.flatnonzero(~done)
        if active.size == 0:
            break
        old = centres[active]
        new_labels = _nearest(x, old, missing[active])
        one_hot = (new_labels[:, None, :] == np.arange(k_max)[None, :, None]).astype(float)
        counts = one_hot.sum(axis=2)  # (A, k_max)
        sums = one_hot @ x  # (A, k_max, d)
        empty = (counts == 0) & ~missing[active]
        if legacy:
            new = np.where(counts[..., None] > 0, sums / np.maximum(counts, 1.0)[..., None], old)
            if empty.any():
                _relocate_empty(x, old, new, new_labels, empty)
        else:
            if empty.any():
                _relocate_like_sklearn(x, old, sums, counts, new_labels, empty)
            # scikit-learn's _average_centers multiplies by the reciprocal.
            new = sums * (1.0 / np.maximum(counts, 1.0))[..., None]
            if (empty := (counts == 0) & ~missing[active]).any():
                _park_empty_like_sklearn(new, sums, counts, empty, missing[active])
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


def _relocate_like_sklearn(
    x: np.ndarray,
    old: np.ndarray,
    sums: np.ndarray,
    counts: np.ndarray,
    labels: np.ndarray,
    empty: np.ndarray,
) -> None:
    """Re-seed each empty cluster on a far point, in place on ``sums``/``counts``.

    scikit-learn's ``_relocate_empty_clusters_dense``: the points farthest from the
    centre they were assigned to (``argpartition(distances, -n_empty)``, read from the
    end) go, one per empty cluster in index order, from their cluster (whose sum and
    count lose them) to the empty one; nothing moves when every point sits on its centre
    (more clusters than distinct points). Rare, so a loop.
    """
    for a in np.flatnonzero(empty.any(axis=1)):
        clusters = np.flatnonzero(empty[a])
        distances = ((x - old[a, labels[a]]) ** 2).sum(axis=1)
        if distances.max() == 0:
            continue
        far = np.argpartition(distances, -clusters.size)[: -clusters.size - 1 : -1]
        for cluster, point in zip(clusters, far, strict=True):
            source = labels[a, point]
            sums[a, source] -= x[point]
            sums[a, cluster] = x[point]
            counts[a, cluster] = 1.0
            counts[a, source] -= 1.0


def _park_empty_like_sklearn(
    new: np.ndarray, sums: np.ndarray, counts: np.ndarray, empty: np.ndarray, missing: np.ndarray
) -> None:
    """Clusters still empty after relocation take the largest cluster's centre.

    scikit-learn's ``_average_centers`` walks the clusters in order, dividing each sum by
    its count in place and copying the largest cluster's row into empty ones, so an empty
    cluster before the largest copies its raw sum. Reproduced as is (only windows with
    fewer distinct points than clusters get here).
    """
    for a in np.flatnonzero(empty.any(axis=1)):
        largest = int(np.argmax(np.where(missing[a], -np.inf, counts[a])))
        for cluster in np.flatnonzero(empty[a]):
            new[a, cluster] = new[a, largest] if cluster > largest else sums[a, largest]


def _relocate_empty(
    x: np.ndarray, old: np.ndarray, new: np.ndarray, labels: np.ndarray, empty: np.ndarray
) -> None:
    """The earlier release's relocation (legacy fits only): each empty cluster moves onto
    a far point (in place, in ``new``), the farthest first; its old cluster keeps it."""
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
    legacy: bool = False,
    total: float | None = None,
) -> _Params:
    """Weights, means and regularised covariances from responsibilities (C, n).

    scikit-learn's ``_estimate_gaussian_parameters``, with the mass ``nk = sum(r) +
    floor``: ``mean = sum(r x) / nk`` and ``cov = sum(r (x - mean)(x - mean)^T) / nk +
    reg_covar I``, here from the moments ``S = sum r``, ``Sx``, ``Sxx`` of the centred data
    as ``(Sxx - mean Sx^T - Sx mean^T + S mean mean^T) / nk``. For an empty component
    (S = 0) that is scikit-learn's mean at the origin of the original coordinates (ALP 0:
    never picked for sampling) and covariance reg_covar I. Weights are the masses over
    their sum, or over ``total`` (scikit-learn's initialisation divides by n).
    ``origin`` is the original coordinates' origin in the centred ones (minus the
    centre). ``legacy``: the earlier release's arithmetic, ``(Sx - floor origin) / nk``
    and ``Sxx / nk - mean mean^T``, which put an empty component at twice the window's
    mean with a covariance that needed extra ridge.
    """
    d = origin.size
    moments = resp @ features  # (C, d^2 + d + 1): sum r x x^T, sum r x, sum r
    raw_mass = moments[:, -1]
    mass = raw_mass + _MASS_FLOOR
    first = moments[:, d * d : d * d + d]
    second = moments[:, : d * d].reshape(-1, d, d)
    if legacy:
        means = (first - _MASS_FLOOR * origin) / mass[:, None]
        covariances = second / mass[:, None, None] - means[:, :, None] * means[:, None, :]
    else:
        means = (first + _MASS_FLOOR * origin) / mass[:, None]
        cross = means[:, :, None] * first[:, None, :]
        covariances = (
            second
            - cross
            - np.swapaxes(cross, 1, 2)
            + raw_mass[:, None, None] * (means[:, :, None] * means[:, None, :])
        ) / mass[:, None, None]
    covariances[:, np.arange(d), np.arange(d)] += reg_covar
    if total is None:
        log_weights = np.log(mass) - np.log(np.add.reduceat(mass, layout.starts))[layout.model_of]
    else:
        log_weights = np.log(mass) - math.log(total)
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
    # Per-model log-sum-exp over its segment of components. The peak (a maximum, exact
    # in any order) comes from the components laid out (M, k_max, n), padding at -inf:
    # a third of the cost of maximum.reduceat over segments.
    padded = np.full((layout.ks.size, int(layout.ks.max()), weighted.shape[1]), -np.inf)
    padded[layout.present] = weighted
    peak = padded.max(axis=1)  # (M, n)
    scaled = np.exp(weighted - peak[layout.model_of])
    total = np.add.reduceat(scaled, layout.starts, axis=0)
    log_norm = peak + np.log(total)
    return log_norm, scaled / total[layout.model_of]
