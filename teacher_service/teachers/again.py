"""AGAIN: Alp-Gmm And Inferred progress Niches (AGAIN Sec. 3, appendix B Alg. 5).

The second run mixes the expert curriculum (IN-P, IN-T or IN-R) with a fresh,
low-exploration ALP-GMM that has no random bootstrap and receives every episode. Tasks
come uniformly from the box with probability ``rho_low`` (2%); otherwise one Gaussian is
picked proportionally to LP over the union of the current IN GMM (with its first-run LP
values) and the live ALP-GMM's current GMM, which shifts sampling toward IN while the
live teacher finds no progress and toward the live teacher once it does. Before the
live ALP-GMM's first fit only the IN Gaussians are used.

IN-R's reward window only counts tasks that were drawn from an IN Gaussian, so the
teacher remembers the origin of the tasks it issued (the last ``_MAX_PENDING``); a
reported task it did not issue counts as not-from-IN.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from teacher_service.teachers.alp_gmm import ALPGMMTeacher
from teacher_service.teachers.base import CurriculumState, Teacher, gaussian_views
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.niches import ExpertCurriculum, load_niches

__all__ = ["AGAINPoolTeacher", "AGAINRewardTeacher", "AGAINTeacher", "AGAINTimeTeacher"]

_MAX_PENDING = 10_000


class AGAINTeacher(Teacher):
    """IN mixed with a low-exploration ALP-GMM."""

    variant: ClassVar[str]

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = (-150.0, 350.0),
        prior: dict[str, Any] | None = None,
        rho_low: float = 0.02,
        delta_lp: float = 0.1,
        update_rate: int = 250,
        reward_window: int = 50,
        fit_rate: int = 250,
        min_components: int = 2,
        max_components: int = 10,
        em_max_iter: int = 100,
        gmm_backend: str = "numpy",
    ) -> None:
        """
        Args:
            low, high, seed, reward_range: as for every teacher; must match the prior's.
            prior: the first run's ``export_prior()`` (required).
            rho_low: probability of a uniformly random task (2%).
            delta_lp, update_rate, reward_window: the IN part (see :mod:`niches`).
            fit_rate, min_components, max_components, em_max_iter, gmm_backend: the live
                ALP-GMM (see :class:`ALPGMMTeacher`); it runs with rho = 0 and no bootstrap.
        """
        super().__init__(low, high, seed, reward_range)
        if not 0.0 <= float(rho_low) <= 1.0:
            raise ValueError(f"rho_low must be a probability in [0, 1], got {rho_low}")
        self.rho_low = float(rho_low)
        niches = load_niches(prior, self, delta_lp)
        self.curriculum = ExpertCurriculum(
            niches, self.variant, delta_lp, update_rate, reward_window
        )
        # The live teacher's fits draw their seeds from a stream of their own.
        live_seed = int(np.random.SeedSequence(self.seed).spawn(1)[0].generate_state(1)[0])
        self.alp_gmm = ALPGMMTeacher(
            low,
            high,
            live_seed,
            reward_range,
            rho=0.0,
            fit_rate=fit_rate,
            min_components=min_components,
            max_components=max_components,
            random_bootstrap=False,
            em_max_iter=em_max_iter,
            gmm_backend=gmm_backend,
        )
        self._pending: OrderedDict[bytes, bool] = OrderedDict()
        self._composite_key: tuple[int, int] | None = None
        self._composite: ALPMixture | None = None

    def use_fitter(self, fitter: Any) -> None:
        self.alp_gmm.use_fitter(fitter)

    def composite(self) -> ALPMixture | None:
        """Union of the current IN GMM and the live ALP-GMM's GMM (None if both empty)."""
        key = (self.curriculum.index, self.alp_gmm.fit_count)
        if key != self._composite_key:
            parts = [m for m in (self.curriculum.current(), self.alp_gmm.mixture) if m is not None]
            self._composite = ALPMixture.union(parts) if parts else None
            self._composite_key = key
        return self._composite

    def _sample(self) -> np.ndarray:
        mixture = self.composite()
        if mixture is None or self._rng.random() < self.rho_low:
            task, from_in = self.space.uniform(self._rng), False
        else:
            task, index = mixture.sample_task(self._rng, self.space)
            from_in = mixture.sources[index] == "in"
        self._pending[task.tobytes()] = from_in
        if len(self._pending) > _MAX_PENDING:
            self._pending.popitem(last=False)
        return task

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        from_in = self._pending.pop(task.tobytes(), False)
        self.alp_gmm._record(task, raw_reward)
        self.curriculum.observe(reward, from_in)

    def curriculum_state(self) -> CurriculumState:
        mixture = self.composite()
        return CurriculumState(
            algorithm=self.name,
            episodes=self.episodes,
            fit_count=self.alp_gmm.fit_count,
            random_ratio=1.0 if mixture is None else self.rho_low,
            gaussians=() if mixture is None else gaussian_views(mixture),
            in_index=self.curriculum.index,
            in_length=len(self.curriculum),
            extra=self.curriculum.extra(),
        )

    def export_prior(self) -> dict[str, Any]:
        """The live ALP-GMM's C_raw/R_raw: a second run can seed a third."""
        return self.alp_gmm.export_prior()

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "rho_low": self.rho_low,
            **self.curriculum.hyperparameters(),
            "alp_gmm": self.alp_gmm.hyperparameters(),
        }

    def upgrade_hyperparameters(self, saved: dict[str, Any]) -> dict[str, Any]:
        if isinstance(saved.get("alp_gmm"), dict):
            return {**saved, "alp_gmm": self.alp_gmm.upgrade_hyperparameters(saved["alp_gmm"])}
        return saved

    def _state(self) -> dict[str, Any]:
        return {
            "curriculum": self.curriculum.to_state(),
            "alp_gmm": self.alp_gmm.state_dict(),
            "pending_tasks": np.array(
                [np.frombuffer(k, dtype=np.float64) for k in self._pending],
                dtype=np.float64,
            ).reshape(-1, self.space.dim),
            "pending_from_in": np.array(list(self._pending.values()), dtype=bool),
        }

    def _restore(self, state: dict[str, Any]) -> None:
        tasks = np.asarray(state["pending_tasks"], dtype=np.float64).reshape(-1, self.space.dim)
        from_in = np.asarray(state["pending_from_in"], dtype=bool).reshape(-1)
        if tasks.shape[0] != from_in.size:
            raise ValueError("pending_tasks and pending_from_in differ in length")
        self.alp_gmm.load_state_dict(state["alp_gmm"])
        self.curriculum.restore(state["curriculum"])
        self._pending = OrderedDict(
            (np.ascontiguousarray(t).tobytes(), bool(f))
            for t, f in zip(tasks, from_in, strict=True)
        )
        self._composite_key = None


class AGAINPoolTeacher(AGAINTeacher):
    """AGAIN-P: IN-P's pooled niches mixed with a live ALP-GMM."""

    name = "again-p"
    variant = "p"


class AGAINTimeTeacher(AGAINTeacher):
    """AGAIN-T: IN-T's time-stepped niches mixed with a live ALP-GMM."""

    name = "again-t"
    variant = "t"


class AGAINRewardTeacher(AGAINTeacher):
    """AGAIN-R: IN-R's reward-stepped niches mixed with a live ALP-GMM."""

    name = "again-r"
    variant = "r"
