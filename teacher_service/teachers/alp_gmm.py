"""ALP-GMM: the high-exploration teacher of the first run (AGAIN appendix A, Alg. 1).

Every episode's absolute learning progress is computed against the whole history
(:mod:`alp`); every ``fit_rate`` episodes, mixtures of ``min_components`` to
``max_components`` full-covariance Gaussians are fitted on the last ``fit_rate``
``[task..., alp]`` vectors and the one with the lowest AIC is kept. Tasks come
uniformly from the box with probability ``rho`` (and during the bootstrap), otherwise
from a Gaussian picked proportionally to its learning progress.

Each fit is book-kept (weights, means, covariances, episode count) so that the run can
be distilled into a prior for IN/AGAIN (:mod:`prior`).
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

__all__ = ["LEGACY_GMM_BACKEND", "ALPGMMTeacher"]

LEGACY_GMM_BACKEND = "sklearn"
"""The refit backend of teachers stored before ``gmm_backend`` existed (schema 1)."""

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
        reward_range: Sequence[float] = (-150.0, 350.0),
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
            seed: the run's seed; the fits' seeds are drawn from it.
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

    @property
    def mixture(self) -> ALPMixture | None:
        """The current GMM, or None before the first fit."""
        return self.fits[-1][1] if self.fits else None

    @property
    def fit_count(self) -> int:
        return len(self.fits)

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
        job = GMMFitJob(
            window=window,
            seed=int(self._rng.integers(2**31 - 1)),
            min_components=self.min_components,
            max_components=self.max_components,
            max_iter=self.em_max_iter,
            backend=self.gmm_backend,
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

    def export_prior(self) -> dict[str, Any]:
        """C_raw (every fitted GMM) and R_raw (AGAIN appendix B) as a versioned dict.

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
        return Prior(self.space, self.reward_range, tuple(gmms), self.episodes).to_dict()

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
        return {
            "history": self.history.to_state(),
            "fit_episodes": np.array([episode for episode, _ in self.fits], dtype=np.int64),
            "fits": [mixture.to_state() for _, mixture in self.fits],
        }

    def _restore(self, state: dict[str, Any]) -> None:
        episodes = np.asarray(state["fit_episodes"], dtype=np.int64).reshape(-1)
        fits = [ALPMixture.from_state(s) for s in state["fits"]]
        if episodes.size != len(fits):
            raise ValueError("fit_episodes and fits differ in length")
        history = ALPHistory.from_state(self.space.dim, state["history"])
        self.history = history
        self.fits = list(zip((int(e) for e in episodes), fits, strict=True))
