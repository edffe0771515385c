"""The ALP-GMM refit as a self-contained job (AGAIN appendix A, Alg. 1, line "fit GMM").

A refit needs only the last ``fit_rate`` ``[task..., alp]`` vectors and a seed, so it is
packaged as a :class:`GMMFitJob`: a small picklable value that can run in the teacher's
own process or be shipped to a worker process by the service (:mod:`teacher_service.
offload`) without sending the teacher's whole history. A *fitter* is any callable that
turns a job into the fitted :class:`ALPMixture`; teachers call theirs synchronously, so
where it runs changes nothing in the results.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.mixture import GaussianMixture

from teacher_service.teachers.gaussians import ALPMixture

__all__ = ["Fitter", "GMMFitJob", "fit_in_process"]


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

    def run(self) -> ALPMixture:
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
