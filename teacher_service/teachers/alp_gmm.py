"""ALP-GMM: the high-exploration teacher of the first run (AGAIN appendix A, Alg. 1).

Every episode's absolute learning progress is computed against the whole history
(:mod:`alp`); every ``fit_rate`` episodes, mixtures of ``min_components`` to
``max_components`` full-covariance Gaussians are fitted on the last ``fit_rate``
``[task..., alp]`` vectors and the one with the lowest AIC is kept. Tasks come
uniformly from the box with probability ``rho`` (and during the bootstrap), otherwise
from a Gaussian picked proportionally to its learning progress.

Each fit is book-kept (weights, means, covariances, episode count) so that the run can
be distilled into a prior for IN/AGAIN (:mod:`prior`).

Fit seeding follows the reference (flowersteam/teachDeepRL and meta-acl,
``teachers/algos/alp_gmm.py``): it builds its nine ``GaussianMixture`` objects once with
``random_state`` = the teacher's seed and refits the same objects, and scikit-learn
turns an integer ``random_state`` into a fresh ``RandomState(seed)`` at every ``fit``,
so every refit (and every k) starts from the same random stream, and fitting draws
nothing from the stream that samples tasks. Here every refit gets :attr:`fit_seed`
(the teacher's seed, reduced below 2**32); see :mod:`gmm_fit`. Teachers restored from a
state of an earlier release (no ``fit_seed`` in it) keep that release's rule, a fresh
seed drawn from the task RNG per refit and the earlier numpy arithmetic, so that they
continue exactly as they were created.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from teacher_service.teachers.alp import ALPHistory
from teacher_service.teachers.base import CurriculumState, Teacher, gaussian_views
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.gmm_fit import Fitter, GMMFitJob, check_backend, fit_in_process
from teacher_service.teachers.prior import Prior, PriorGMM
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = ["FIT_SEED_MODULUS", "LEGACY_GMM_BACKEND", "ALPGMMTeacher"]

LEGACY_GMM_BACKEND = "sklearn"
"""The refit backend of teachers stored before ``gmm_backend`` existed (schema 1)."""

FIT_SEED_MODULUS = 2**32
"""Fit seeds are ``random_state`` values: scikit-learn's RandomState takes 0..2**32 - 1."""

# R_raw: mean return of the last episodes run under each GMM (AGAIN appendix B, Eq. 5).
PRIOR_REWARD_WINDOW = 50


class ALPGMMTeacher(Teacher):
    """Absolute Learning Progress Gaussian Mixture Model teacher."""

    name = "alp-gmm"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        rho: float = 0.1,
        fit_rate: int = 250,
        min_components: int = 2,
        max_components: int = 10,
        random_bootstrap: bool = True,
        em_max_iter: int = 100,
        gmm_backend: str = "numpy",
    ) -> None:
        """
        Args:
            low, high: corners of the task box.
            seed: the run's seed; every refit is seeded with it (as the reference).
            reward_range: returns mapped to [0, 1] (clipped) before computing ALP.
            rho: probability of a uniformly random task (rho_high = 10% in the AGAIN
                paper's first run; the 2019 ALP-GMM default was 20%).
            fit_rate: N, episodes between fits and the size of the fitting window (250).
            min_components, max_components: the range of mixture sizes tried (2..k_max=10).
            random_bootstrap: sample uniformly until the first fit (the first
                ``fit_rate`` episodes). AGAIN's second-run ALP-GMM has none.
            em_max_iter: EM iterations per fit (scikit-learn's default; one EM init).
            gmm_backend: how refits run: ``"numpy"`` (batched over every k, several
                times faster) or ``"sklearn"`` (the reference implementation's library);
                the same algorithm either way (see :mod:`gmm_fit`).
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
        if int(em_max_iter) < 1:
            raise ValueError(f"em_max_iter must be >= 1, got {em_max_iter}")
        self.rho = float(rho)
        self.fit_rate = int(fit_rate)
        self.min_components = int(min_components)
        self.max_components = int(max_components)
        self.random_bootstrap = bool(random_bootstrap)
        self.em_max_iter = int(em_max_iter)
        self.gmm_backend = check_backend(gmm_backend)
        self.history = ALPHistory(self.space.dim)
        self.fits: list[tuple[int, ALPMixture]] = []
        """Every fit so far: (episode count at the fit, mixture)."""
        self.fitter: Fitter = fit_in_process
        """Where refits run (not part of the state: the result is the same anywhere)."""
        self.fit_seed: int | None = self.seed % FIT_SEED_MODULUS
        """The ``random_state`` of every refit; None for a teacher restored from an
        earlier release's state, which draws one per refit from its RNG (legacy)."""

    @property
    def mixture(self) -> ALPMixture | None:
        """The current GMM, or None before the first fit."""
        return self.fits[-1][1] if self.fits else None

    @property
    def fit_count(self) -> int:
        return len(self.fits)

    def curriculum_version(self) -> int:
        return len(self.fits)

    def next_update_refits(self) -> bool:
        return (len(self.history) + 1) % self.fit_rate == 0

    def _sample(self) -> np.ndarray:
        mixture = self.mixture
        if mixture is None or self._rng.random() < self.rho:
            return self.space.uniform(self._rng)
        return mixture.sample_task(self._rng, self.space)[0]

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        alp = self.history.alp(task, reward)
        self.history.add(task, reward, alp)
        if len(self.history) % self.fit_rate == 0:
            self._fit()

    def _fit(self) -> None:
        window = np.column_stack(
            [self.history.tasks[-self.fit_rate :], self.history.alps[-self.fit_rate :]]
        )
        if self.fit_seed is None:  # restored from an earlier release: as it was created
            seed, legacy = int(self._rng.integers(2**31 - 1)), True
        else:
            seed, legacy = self.fit_seed, False
        job = GMMFitJob(
            window=window,
            seed=seed,
            min_components=self.min_components,
            max_components=self.max_components,
            max_iter=self.em_max_iter,
            backend=self.gmm_backend,
            legacy=legacy,
        )
        self.fits.append((len(self.history), self.fitter(job)))

    def use_fitter(self, fitter: Fitter) -> None:
        self.fitter = fitter

    def curriculum_state(self) -> CurriculumState:
        mixture = self.mixture
        bootstrapping = mixture is None
        return CurriculumState(
            algorithm=self.name,
            episodes=self.episodes,
            fit_count=self.fit_count,
            random_ratio=1.0 if bootstrapping else self.rho,
            gaussians=() if mixture is None else gaussian_views(mixture),
        )

    def export_prior(self) -> Prior:
        """C_raw (every fitted GMM) and R_raw (AGAIN appendix B).

        R_raw[t] is the mean normalised return of the last 50 episodes reported while
        GMM t was the current one; for a GMM fitted at the very end of the run (no
        episode under it yet) the last 50 episodes before the fit stand in.
        """
        rewards = self.history.rewards
        gmms = []
        for t, (episode, mixture) in enumerate(self.fits):
            end = self.fits[t + 1][0] if t + 1 < len(self.fits) else len(rewards)
            start = max(episode, end - PRIOR_REWARD_WINDOW)
            if end == episode:
                start = max(0, end - PRIOR_REWARD_WINDOW)
            gmms.append(PriorGMM(episode, mixture, float(np.mean(rewards[start:end]))))
        return Prior(self.space, self.reward_range, tuple(gmms), self.episodes)

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "rho": self.rho,
            "fit_rate": self.fit_rate,
            "min_components": self.min_components,
            "max_components": self.max_components,
            "random_bootstrap": self.random_bootstrap,
            "em_max_iter": self.em_max_iter,
            "gmm_backend": self.gmm_backend,
        }

    def upgrade_hyperparameters(self, saved: dict[str, Any]) -> dict[str, Any]:
        # States saved before gmm_backend existed were fitted by scikit-learn.
        return {"gmm_backend": LEGACY_GMM_BACKEND, **saved}

    def _state(self) -> dict[str, Any]:
        state: dict[str, Any] = {
            "history": self.history.to_state(),
            "fit_episodes": np.array([episode for episode, _ in self.fits], dtype=np.int64),
            "fits": [mixture.to_state() for _, mixture in self.fits],
        }
        if self.fit_seed is not None:  # absent: the legacy per-refit seeds
            state["fit_seed"] = self.fit_seed
        return state

    def _restore(self, state: dict[str, Any]) -> None:
        episodes = np.asarray(state["fit_episodes"], dtype=np.int64).reshape(-1)
        fits = [ALPMixture.from_state(s) for s in state["fits"]]
        if episodes.size != len(fits):
            raise ValueError("fit_episodes and fits differ in length")
        history = ALPHistory.from_state(self.space.dim, state["history"])
        # States written before fit_seed existed refitted with a seed drawn per refit.
        fit_seed = state.get("fit_seed")
        if fit_seed is not None:
            valid = isinstance(fit_seed, int | np.integer) and not isinstance(fit_seed, bool)
            if not valid or not 0 <= fit_seed < FIT_SEED_MODULUS:
                raise ValueError(f"fit_seed must be an integer in [0, 2**32), got {fit_seed!r}")
            fit_seed = int(fit_seed)
        self.history = history
        self.fits = list(zip((int(e) for e in episodes), fits, strict=True))
        self.fit_seed = fit_seed
