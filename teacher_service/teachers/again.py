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

The end of the expert curriculum (AGAIN-R, ``stop_at_end``). The paper does not mention
it, but the code behind its numbers (flowersteam/meta-acl ``teachDRL/teachers/algos/
egt.py``, ``EGT.update`` with ``stop_R``; its ``run.py`` always sets ``stop_R`` when the
live ALP-GMM is used) ends the expert curriculum: every episode reported while IN-R is
on the last GMM of C *and* the live ALP-GMM has been fitted counts (all episodes, not only
those drawn from IN; the condition is checked before the episode is applied, so the
episode that reaches the last GMM or brings the first fit does not count); at the
``stop_after``-th (250) the IN Gaussians are dropped for good and the random ratio becomes
``rho_after_stop`` (10%): from the next task on, AGAIN-R is a plain ALP-GMM (the live
one, with its own fits; the live teacher's own rho plays no part, as in the reference,
which samples the union itself). The episode that triggers the stop still reaches the
live ALP-GMM but no longer the reward window.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from teacher_service.teachers.alp_gmm import ALPGMMTeacher
from teacher_service.teachers.base import CurriculumState, Teacher, gaussian_views
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.niches import (
    ExpertCurriculum,
    load_niches,
    upgrade_in_hyperparameters,
)
from teacher_service.teachers.prior import Prior
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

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
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        prior: Prior | None = None,
        rho_low: float = 0.02,
        delta_lp: float = 0.1,
        update_rate: int = 250,
        reward_window: int = 10,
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
            delta_lp, update_rate, reward_window: the IN part (see :mod:`niches`;
                the reward window of 10 is the reference scripts').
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
        self._composite_key: tuple[int, int, bool] | None = None
        self._composite: ALPMixture | None = None
        # The end of the expert curriculum (AGAIN-R only; off for P and T).
        self.stop_at_end = False
        self.stop_after = 250
        self.rho_after_stop = 0.1
        self.episodes_at_end = 0
        """Episodes reported on C's last GMM after the live ALP-GMM's first fit."""
        self.in_stopped = False
        """True once the IN Gaussians are dropped (plain ALP-GMM from then on)."""

    def use_fitter(self, fitter: Any) -> None:
        self.alp_gmm.use_fitter(fitter)

    def curriculum_version(self) -> int:
        # Each part only ever moves forward, so their sum changes whenever one does.
        live = self.alp_gmm.curriculum_version()
        return live + self.curriculum.index + int(self.in_stopped)

    def next_update_refits(self) -> bool:
        return self.alp_gmm.next_update_refits()  # every episode reaches the live ALP-GMM

    def composite(self) -> ALPMixture | None:
        """Union of the current IN GMM and the live ALP-GMM's GMM (None if both empty);
        only the live GMM once the expert curriculum has ended."""
        key = (self.curriculum.index, self.alp_gmm.fit_count, self.in_stopped)
        if key != self._composite_key:
            expert = None if self.in_stopped else self.curriculum.current()
            parts = [m for m in (expert, self.alp_gmm.mixture) if m is not None]
            self._composite = ALPMixture.union(parts) if parts else None
            self._composite_key = key
        return self._composite

    @property
    def random_ratio(self) -> float:
        return self.rho_after_stop if self.in_stopped else self.rho_low

    def _draw(self) -> tuple[np.ndarray, int | None]:
        """One task and the index in :meth:`composite` of the Gaussian it came from
        (None for a uniform draw); the IN Gaussians come first in the composite."""
        mixture = self.composite()
        if mixture is None or self._rng.random() < self.random_ratio:
            return self.space.uniform(self._rng), None
        return mixture.sample_task(self._rng, self.space)

    def _sample(self) -> np.ndarray:
        task, index = self._draw()
        mixture = self.composite()
        from_in = index is not None and mixture is not None and mixture.sources[index] == "in"
        self._pending[task.tobytes()] = from_in
        if len(self._pending) > _MAX_PENDING:
            self._pending.popitem(last=False)
        return task

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        from_in = self._pending.pop(task.tobytes(), False)
        # As in the reference, the stop condition is read before this episode is applied.
        if (
            self.stop_at_end
            and not self.in_stopped
            and self.curriculum.at_last
            and self.alp_gmm.fit_count > 0
        ):
            self.episodes_at_end += 1
            self.in_stopped = self.episodes_at_end >= self.stop_after
        self.alp_gmm._record(task, raw_reward)
        if not self.in_stopped:
            self.curriculum.observe(reward, from_in)

    def curriculum_state(self) -> CurriculumState:
        mixture = self.composite()
        return CurriculumState(
            algorithm=self.name,
            episodes=self.episodes,
            fit_count=self.alp_gmm.fit_count,
            random_ratio=1.0 if mixture is None else self.random_ratio,
            gaussians=() if mixture is None else gaussian_views(mixture),
            in_index=self.curriculum.index,
            in_length=len(self.curriculum),
            extra=self._extra(),
        )

    def _extra(self) -> dict[str, float]:
        extra = self.curriculum.extra()
        if self.stop_at_end:
            extra["episodes_at_end"] = float(self.episodes_at_end)
            extra["in_stopped"] = 1.0 if self.in_stopped else 0.0
        return extra

    def export_prior(self) -> Prior:
        """The live ALP-GMM's C_raw/R_raw: a second run can seed a third."""
        return self.alp_gmm.export_prior()

    def hyperparameters(self) -> dict[str, Any]:
        values = {
            "rho_low": self.rho_low,
            **self.curriculum.hyperparameters(),
            "alp_gmm": self.alp_gmm.hyperparameters(),
        }
        if self.variant == "r":
            values["stop_at_end"] = self.stop_at_end
            values["stop_after"] = self.stop_after
            values["rho_after_stop"] = self.rho_after_stop
        return values

    def upgrade_hyperparameters(self, saved: dict[str, Any]) -> dict[str, Any]:
        saved = upgrade_in_hyperparameters(self.variant, saved)
        if self.variant == "r" and "stop_at_end" not in saved:
            # Saved before the stop rule existed: those teachers never stopped.
            saved = {**saved, "stop_at_end": False, "stop_after": 250, "rho_after_stop": 0.1}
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
            "episodes_at_end": self.episodes_at_end,
            "in_stopped": self.in_stopped,
        }

    def _restore(self, state: dict[str, Any]) -> None:
        tasks = np.asarray(state["pending_tasks"], dtype=np.float64).reshape(-1, self.space.dim)
        from_in = np.asarray(state["pending_from_in"], dtype=bool).reshape(-1)
        if tasks.shape[0] != from_in.size:
            raise ValueError("pending_tasks and pending_from_in differ in length")
        # States saved before the stop rule existed hold neither (that rule was off).
        episodes_at_end = int(state.get("episodes_at_end", 0))
        in_stopped = bool(state.get("in_stopped", False))
        if episodes_at_end < 0 or (in_stopped and not self.stop_at_end):
            raise ValueError("inconsistent end-of-curriculum state")
        self.alp_gmm.load_state_dict(state["alp_gmm"])
        self.curriculum.restore(state["curriculum"])
        self._pending = OrderedDict(
            (np.ascontiguousarray(t).tobytes(), bool(f))
            for t, f in zip(tasks, from_in, strict=True)
        )
        self.episodes_at_end = episodes_at_end
        self.in_stopped = in_stopped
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
    """AGAIN-R: IN-R's reward-stepped niches mixed with a live ALP-GMM, then, once the
    expert curriculum has ended (``stop_at_end``), the live ALP-GMM alone."""

    name = "again-r"
    variant = "r"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        prior: Prior | None = None,
        rho_low: float = 0.02,
        delta_lp: float = 0.1,
        update_rate: int = 250,
        reward_window: int = 10,
        fit_rate: int = 250,
        min_components: int = 2,
        max_components: int = 10,
        em_max_iter: int = 100,
        gmm_backend: str = "numpy",
        advance_on_tie: bool = False,
        stop_at_end: bool = True,
        stop_after: int = 250,
        rho_after_stop: float = 0.1,
    ) -> None:
        """
        Args:
            advance_on_tie: IN-R also advances when the window mean equals R[i] (see
                :class:`~teacher_service.teachers.niches.INRewardTeacher`).
            stop_at_end: end the expert curriculum (module docstring): on by default,
                as in every reference AGAIN-R run; students stored by releases without
                the rule keep it off.
            stop_after: episodes on C's last GMM (after the live ALP-GMM's first fit)
                before the stop (250 in the reference).
            rho_after_stop: random ratio after the stop (10% in the reference).
            The others: as for :class:`AGAINTeacher`.
        """
        super().__init__(
            low,
            high,
            seed,
            reward_range,
            prior,
            rho_low,
            delta_lp,
            update_rate,
            reward_window,
            fit_rate,
            min_components,
            max_components,
            em_max_iter,
            gmm_backend,
        )
        if int(stop_after) < 1:
            raise ValueError(f"stop_after must be >= 1, got {stop_after}")
        if not 0.0 <= float(rho_after_stop) <= 1.0:
            raise ValueError(
                f"rho_after_stop must be a probability in [0, 1], got {rho_after_stop}"
            )
        self.curriculum.advance_on_tie = bool(advance_on_tie)
        self.stop_at_end = bool(stop_at_end)
        self.stop_after = int(stop_after)
        self.rho_after_stop = float(rho_after_stop)
