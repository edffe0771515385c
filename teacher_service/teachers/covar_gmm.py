"""Covar-GMM (Moulin-Frier et al. 2014), as TeachMyAgent runs it.

Every episode is recorded as a vector ``[task..., time, return]``, where ``time`` is the
episode's position in the current batch of ``fit_rate`` episodes scaled to [0, 1)
(``i / fit_rate``). Every ``fit_rate`` episodes (once ``nb_bootstrap`` episodes have
been seen), Gaussian mixtures of ``min_components`` to ``max_components`` full-covariance
Gaussians are fitted on the last ``fit_rate`` vectors and the one with the lowest AIC is
kept. A Gaussian's learning progress is the covariance of time and return in it: its
positive part by default (the benchmark runs without ``--absolute_lp``), its absolute
value with ``absolute_lp``. A task comes uniformly from the box during the bootstrap and
with probability ``rho``; otherwise from a Gaussian picked proportionally to its
learning progress (uniformly if all are 0), with the time and return coordinates
dropped and the draw clipped to the box.

This follows TeachMyAgent's ``teachers/algos/covar_gmm.py`` (class ``CovarGMM``) with the
arguments of every Covar-GMM run of its benchmark (``benchmark_scripts/
full_benchmark_Covar-GMM.txt``: ``--fit_rate 150 --random_percentage 10 --min_k 2
--max_k 15``): ``fit_rate`` 150, k = 2..14 (``np.arange(2, 15)``), 10% random tasks (the
class defaults are 250, 2..10 and 20%; the command line's 150, 2..9 and 5%). Returns are
raw, as TeachMyAgent's teacher controller gives them without ``--scale_reward`` (which
no benchmark run sets); ``scale_reward=True`` maps them onto [0, 1] with the classroom's
reward range. The fits are the ALP-GMM refit job (:mod:`gmm_fit`: one EM
initialisation per k, seeded with the teacher's seed as the reference's
``GaussianMixture(random_state=seed)``), on scikit-learn by default, so they run off the
service's event loop and in its refit workers like ALP-GMM's. docs/teachers-in-detail.md
("Covar-GMM") lists the details and their sources.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from teacher_service.teachers.alp_gmm import FIT_SEED_MODULUS
from teacher_service.teachers.base import CurriculumState, GaussianView, Teacher
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.gmm_fit import Fitter, GMMFitJob, check_backend, fit_in_process
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = ["CovarGMMTeacher", "CovarMixture"]

_JITTER = 1e-9


@dataclass(frozen=True, eq=False)
class CovarMixture:
    """A fitted mixture over ``[task..., time, return]`` and its learning progress."""

    weights: np.ndarray
    means: np.ndarray
    """(k, d + 2)."""
    covariances: np.ndarray
    """(k, d + 2, d + 2)."""
    absolute_lp: bool
    lp: np.ndarray = field(init=False)
    """Learning progress per Gaussian: cov(time, return), its positive part or |.|."""
    _task_cholesky: np.ndarray = field(init=False, repr=False)
    _pick_cdf: list[float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        weights = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        means = np.asarray(self.means, dtype=np.float64)
        covariances = np.asarray(self.covariances, dtype=np.float64)
        k = weights.size
        if k == 0 or means.ndim != 2 or means.shape[0] != k or means.shape[1] < 3:
            raise ValueError(f"Covar-GMM means must have shape (k, d + 2), got {means.shape}")
        width = means.shape[1]
        if covariances.shape != (k, width, width):
            raise ValueError(
                f"Covar-GMM covariances must have shape ({k}, {width}, {width}), "
                f"got {covariances.shape}"
            )
        finite = np.isfinite(weights).all() and np.isfinite(means).all()
        if not (finite and np.isfinite(covariances).all()):
            raise ValueError("Covar-GMM mixture must be finite")
        covariance = covariances[:, -2, -1]
        lp = np.abs(covariance) if self.absolute_lp else np.maximum(covariance, 0.0)
        total = float(lp.sum())
        probabilities = lp / total if total > 0 else np.full(k, 1.0 / k)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "covariances", covariances)
        object.__setattr__(self, "lp", lp)
        object.__setattr__(self, "_task_cholesky", _cholesky(covariances[:, :-2, :-2]))
        object.__setattr__(self, "_pick_cdf", np.cumsum(probabilities).tolist())

    @property
    def size(self) -> int:
        return int(self.weights.size)

    def sample_task(self, rng: np.random.Generator) -> np.ndarray:
        """A draw from a Gaussian picked proportionally to its LP, time and return
        dropped (the task marginal of the joint draw the reference makes)."""
        cdf = self._pick_cdf
        index = min(bisect.bisect_right(cdf, rng.random() * cdf[-1]), len(cdf) - 1)
        noise = rng.standard_normal(self._task_cholesky.shape[-1])
        return self.means[index, :-2] + self._task_cholesky[index] @ noise

    def to_state(self) -> dict[str, Any]:
        return {
            "weights": self.weights.copy(),
            "means": self.means.copy(),
            "covariances": self.covariances.copy(),
        }

    @classmethod
    def from_state(cls, state: dict[str, Any], absolute_lp: bool) -> CovarMixture:
        return cls(
            np.asarray(state["weights"], dtype=np.float64),
            np.asarray(state["means"], dtype=np.float64),
            np.asarray(state["covariances"], dtype=np.float64),
            absolute_lp,
        )


def _cholesky(covariances: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.cholesky(covariances)
    except np.linalg.LinAlgError:
        eye = np.eye(covariances.shape[-1])
        symmetric = 0.5 * (covariances + np.swapaxes(covariances, -1, -2))
        return np.linalg.cholesky(symmetric + _JITTER * eye)


class CovarGMMTeacher(Teacher):
    """GMMs over (task, time, return); progress is the time-return covariance."""

    name = "covar-gmm"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        rho: float = 0.1,
        fit_rate: int = 150,
        min_components: int = 2,
        max_components: int = 14,
        nb_bootstrap: int | None = None,
        absolute_lp: bool = False,
        scale_reward: bool = False,
        em_max_iter: int = 100,
        gmm_backend: str = "sklearn",
    ) -> None:
        """
        Args:
            rho: probability of a uniformly random task after the bootstrap (0.1, the
                benchmark's ``--random_percentage 10``; the class default is 0.2).
            fit_rate: episodes between fits, the fitting window and the period of the
                time coordinate (150, the benchmark's; the class default is 250).
            min_components, max_components: the mixture sizes tried, both included
                (2..14: the benchmark's ``--min_k 2 --max_k 15``, ``np.arange(2, 15)``;
                the class default is 2..10).
            nb_bootstrap: episodes of uniform tasks before fits start (None: fit_rate).
            absolute_lp: learning progress |cov(time, return)| instead of its positive
                part (the benchmark's default is the positive part).
            scale_reward: fit returns mapped onto [0, 1] by ``reward_range``
                (TeachMyAgent's ``--scale_reward``); False (its default) fits raw returns.
            em_max_iter: EM iterations per fit (scikit-learn's default, the reference's).
            gmm_backend: ``"sklearn"`` (the default: the reference's own fits) or
                ``"numpy"`` (see :mod:`gmm_fit`; on Covar-GMM's windows it breaks ties of
                its k-means++ seeding otherwise than scikit-learn, and the toy scored
                1.7 points lower with it, see docs/teachers-in-detail.md).
        """
        super().__init__(low, high, seed, reward_range)
        if not 0.0 <= float(rho) <= 1.0:
            raise ValueError(f"rho must be a probability in [0, 1], got {rho}")
        if not 2 <= int(min_components) <= int(max_components):
            raise ValueError(
                f"need 2 <= min_components <= max_components, got {min_components}, "
                f"{max_components}"
            )
        if int(fit_rate) < int(max_components):
            raise ValueError(
                f"fit_rate ({fit_rate}) must be at least max_components ({max_components}): "
                "each fit needs at least one point per Gaussian"
            )
        if nb_bootstrap is not None and int(nb_bootstrap) < 1:
            raise ValueError(f"nb_bootstrap must be >= 1 or None, got {nb_bootstrap}")
        if int(em_max_iter) < 1:
            raise ValueError(f"em_max_iter must be >= 1, got {em_max_iter}")
        self.rho = float(rho)
        self.fit_rate = int(fit_rate)
        self.min_components = int(min_components)
        self.max_components = int(max_components)
        self.nb_bootstrap_setting = None if nb_bootstrap is None else int(nb_bootstrap)
        self.nb_bootstrap = self.fit_rate if nb_bootstrap is None else int(nb_bootstrap)
        self.absolute_lp = bool(absolute_lp)
        self.scale_reward = bool(scale_reward)
        self.em_max_iter = int(em_max_iter)
        self.gmm_backend = check_backend(gmm_backend)
        # The reference's self.all_times = np.arange(0, 1, 1 / fit_rate), bit for bit.
        self.times = np.arange(0, 1, 1 / self.fit_rate)[: self.fit_rate]
        self.window = np.empty((0, self.space.dim + 2))
        """The last ``fit_rate`` vectors ``[task..., time, return]`` (all a fit reads)."""
        self.mixture: CovarMixture | None = None
        self.fit_count = 0
        self.fit_seed = self.seed % FIT_SEED_MODULUS
        """Every fit's ``random_state``: the teacher's seed, as the reference."""
        self.fitter: Fitter = fit_in_process

    def curriculum_version(self) -> int:
        return self.fit_count

    def _fits_after(self, count: int) -> bool:
        return count >= self.nb_bootstrap and count % self.fit_rate == 0

    def next_update_refits(self) -> bool:
        return self._fits_after(self.episodes + 1)

    def use_fitter(self, fitter: Fitter) -> None:
        self.fitter = fitter

    def _sample(self) -> np.ndarray:
        # The reference's order: the bootstrap test first, the random draw only after it.
        if (
            self.episodes < self.nb_bootstrap
            or self._rng.random() < self.rho
            or self.mixture is None
        ):
            return self.space.uniform(self._rng)
        return self.space.clip(self.mixture.sample_task(self._rng))

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        count = self.episodes  # the reference's len(self.tasks) before appending
        value = reward if self.scale_reward else raw_reward
        row = np.concatenate([task, [self.times[count % self.fit_rate], value]])
        self.window = np.vstack([self.window[-(self.fit_rate - 1) :], row[None, :]])
        if self._fits_after(count + 1):
            self._fit()

    def _fit(self) -> None:
        job = GMMFitJob(
            window=self.window.copy(),
            seed=self.fit_seed,
            min_components=self.min_components,
            max_components=self.max_components,
            max_iter=self.em_max_iter,
            backend=self.gmm_backend,
        )
        fitted: ALPMixture = self.fitter(job)
        self.mixture = CovarMixture(
            fitted.weights, fitted.means, fitted.covariances, self.absolute_lp
        )
        self.fit_count += 1

    def curriculum_state(self) -> CurriculumState:
        mixture = self.mixture
        bootstrapping = mixture is None or self.episodes < self.nb_bootstrap
        views: tuple[GaussianView, ...] = ()
        if mixture is not None:
            views = tuple(
                GaussianView(
                    weight=float(mixture.weights[i]),
                    mean=tuple(float(x) for x in mixture.means[i, :-2]),
                    covariance=tuple(
                        tuple(float(x) for x in row) for row in mixture.covariances[i, :-2, :-2]
                    ),
                    alp=float(mixture.lp[i]),
                    source=self.name,
                )
                for i in range(mixture.size)
            )
        return CurriculumState(
            algorithm=self.name,
            episodes=self.episodes,
            fit_count=self.fit_count,
            random_ratio=1.0 if bootstrapping else self.rho,
            gaussians=views,
        )

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "rho": self.rho,
            "fit_rate": self.fit_rate,
            "min_components": self.min_components,
            "max_components": self.max_components,
            "nb_bootstrap": self.nb_bootstrap_setting,
            "absolute_lp": self.absolute_lp,
            "scale_reward": self.scale_reward,
            "em_max_iter": self.em_max_iter,
            "gmm_backend": self.gmm_backend,
        }

    def _state(self) -> dict[str, Any]:
        return {
            "window": self.window.copy(),
            "fit_count": self.fit_count,
            "mixture": None if self.mixture is None else self.mixture.to_state(),
        }

    def _restore(self, state: dict[str, Any]) -> None:
        window = np.asarray(state["window"], dtype=np.float64)
        if window.size == 0:
            window = window.reshape(0, self.space.dim + 2)
        if window.ndim != 2 or window.shape[1] != self.space.dim + 2:
            raise ValueError(f"Covar-GMM window must have {self.space.dim + 2} columns")
        if window.shape[0] > self.fit_rate or not np.isfinite(window).all():
            raise ValueError(f"Covar-GMM window must hold at most {self.fit_rate} finite rows")
        fit_count = int(state["fit_count"])
        if fit_count < 0:
            raise ValueError(f"fit_count must be >= 0, got {fit_count}")
        stored = state["mixture"]
        mixture = None if stored is None else CovarMixture.from_state(stored, self.absolute_lp)
        if (mixture is None) != (fit_count == 0):
            raise ValueError("Covar-GMM state has a mixture exactly when it has fitted")
        if mixture is not None and mixture.means.shape[1] != self.space.dim + 2:
            raise ValueError("Covar-GMM mixture does not match the task space")
        self.window = window
        self.fit_count = fit_count
        self.mixture = mixture
