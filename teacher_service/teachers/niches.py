"""Inferred progress Niches: the expert curriculum distilled from a first run.

AGAIN Sec. 3 and appendix B (Algorithms 2-4). The GMMs the first run's ALP-GMM fitted
(C_raw) are filtered to the Gaussians with LP_kt above delta_LP (C), and the second run
samples them, picking a Gaussian proportionally to LP_kt:

- IN-P (pool): all Gaussians of C in one mixture, for the whole run.
- IN-T (time): the current GMM of C advances every ``update_rate`` episodes.
- IN-R (reward): a FIFO window of the last ``reward_window`` returns of tasks drawn from
  IN; when it is full and its mean is strictly above the current GMM's R entry, advance
  (and clear it). The paper gives no window size; the reference experiment scripts
  (flowersteam/meta-acl ``run.py``, ``--r_list_len`` default 10, passed to ``egt.py``'s
  ``EGT``) use 10 returns and ``egt.py`` advances on ``mean > R[i]``, so those are the
  defaults. ``advance_on_tie=True`` advances on ``>=`` instead, as releases before the
  reference check did (students stored by them keep it).

Pure IN does no random sampling. When the first run found no niche at all (C empty, as
in many failed short-walker first runs), there is nothing to sample from and the teacher
falls back to uniform sampling in the box; ``curriculum_state`` shows ``in_length == 0``.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from teacher_service.teachers.base import CurriculumState, Teacher, gaussian_views
from teacher_service.teachers.gaussians import ALPMixture
from teacher_service.teachers.prior import Niches, Prior
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = [
    "ExpertCurriculum",
    "INPoolTeacher",
    "INRewardTeacher",
    "INTimeTeacher",
    "InferredNichesTeacher",
]

VARIANTS = ("p", "t", "r")


class ExpertCurriculum:
    """The IN selection rule over C, shared by pure IN and AGAIN."""

    def __init__(
        self,
        niches: Niches,
        variant: str,
        delta_lp: float,
        update_rate: int,
        reward_window: int,
        advance_on_tie: bool = False,
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"IN variant must be one of {VARIANTS}, got {variant!r}")
        if int(update_rate) < 1:
            raise ValueError(f"update_rate must be >= 1, got {update_rate}")
        if int(reward_window) < 1:
            raise ValueError(f"reward_window must be >= 1, got {reward_window}")
        self.niches = niches
        self.variant = variant
        self.delta_lp = float(delta_lp)
        self.update_rate = int(update_rate)
        self.reward_window = int(reward_window)
        self.advance_on_tie = bool(advance_on_tie)
        self.index = 0
        self.episodes = 0
        self.window: deque[float] = deque(maxlen=self.reward_window)
        self._pool = niches.pool() if variant == "p" else None
        self.fingerprint = _fingerprint(niches)

    def __len__(self) -> int:
        return len(self.niches)

    def current(self) -> ALPMixture | None:
        """The GMM of C tasks are drawn from now (None when C is empty)."""
        if not self.niches.gmms:
            return None
        if self._pool is not None:
            return self._pool
        return self.niches.gmms[self.index]

    def observe(self, reward: float, from_in: bool) -> bool:
        """Record one episode (normalised return); return True if the index advanced."""
        self.episodes += 1
        last = len(self.niches) - 1
        if self.variant == "t" and last > 0:
            advanced = min(self.episodes // self.update_rate, last)
            moved, self.index = advanced != self.index, advanced
            return moved
        if self.variant == "r" and from_in:
            self.window.append(reward)
            full = len(self.window) == self.reward_window
            if full and self.index < last and self._passes(self.window_mean()):
                self.index += 1
                self.window.clear()
                return True
        return False

    def _passes(self, mean: float) -> bool:
        threshold = self.threshold()
        return mean >= threshold if self.advance_on_tie else mean > threshold

    @property
    def at_last(self) -> bool:
        """True when the current GMM is the last one of C (and C is not empty)."""
        return bool(self.niches.gmms) and self.index == len(self.niches) - 1

    def threshold(self) -> float:
        return self.niches.thresholds[self.index] if self.niches.thresholds else float("nan")

    def window_mean(self) -> float:
        return float(np.mean(self.window)) if self.window else float("nan")

    def extra(self) -> dict[str, float]:
        if self.variant == "r":
            return {
                "window_mean": self.window_mean(),
                "window_size": float(len(self.window)),
                "threshold": self.threshold(),
            }
        if self.variant == "t":
            return {"next_advance_episode": float((self.index + 1) * self.update_rate)}
        return {}

    def hyperparameters(self) -> dict[str, Any]:
        values: dict[str, Any] = {
            "delta_lp": self.delta_lp,
            "update_rate": self.update_rate,
            "reward_window": self.reward_window,
        }
        if self.variant == "r":
            values["advance_on_tie"] = self.advance_on_tie
        return values

    def to_state(self) -> dict[str, Any]:
        return {
            "fingerprint": self.fingerprint,
            "index": self.index,
            "episodes": self.episodes,
            "window": np.array(self.window, dtype=np.float64),
        }

    def restore(self, state: dict[str, Any]) -> None:
        if state["fingerprint"] != self.fingerprint:
            raise ValueError(
                "state was saved with another expert curriculum (different prior or delta_lp)"
            )
        index = int(state["index"])
        if not 0 <= index < max(1, len(self.niches)):
            raise ValueError(f"IN index {index} out of range for {len(self.niches)} GMMs")
        window = np.asarray(state["window"], dtype=np.float64).reshape(-1)
        self.index = index
        self.episodes = int(state["episodes"])
        self.window = deque(window.tolist(), maxlen=self.reward_window)


def upgrade_in_hyperparameters(variant: str, saved: dict[str, Any]) -> dict[str, Any]:
    """An IN part's stored hyperparameters, completed for states saved before
    ``advance_on_tie`` existed: those advanced on ``>=``."""
    if variant == "r":
        return {"advance_on_tie": True, **saved}
    return saved


def _fingerprint(niches: Niches) -> str:
    digest = hashlib.sha256()
    for gmm, threshold in zip(niches.gmms, niches.thresholds, strict=True):
        digest.update(gmm.means.tobytes())
        digest.update(gmm.covariances.tobytes())
        digest.update(np.float64(threshold).tobytes())
    return digest.hexdigest()[:16]


def load_niches(prior: Prior | None, teacher: Teacher, delta_lp: float) -> Niches:
    """Check ``prior`` against the teacher's task space and filter it into C and R."""
    if prior is None:
        raise ValueError(
            f"teacher {teacher.name!r} needs a prior: pass prior=<the first run's export_prior()>"
        )
    if not isinstance(prior, Prior):
        raise ValueError(
            f"teacher {teacher.name!r} takes its prior as a Prior (export_prior() returns "
            f"one; Prior.from_dict parses its JSON form), got {type(prior).__name__}"
        )
    if not 0.0 <= float(delta_lp) <= 1.0:
        raise ValueError(f"delta_lp must be in [0, 1] (normalised LP), got {delta_lp}")
    prior.check_compatible(teacher.space, teacher.reward_range)
    return prior.niches(float(delta_lp))


class InferredNichesTeacher(Teacher):
    """IN-P / IN-T / IN-R: sample the expert curriculum C alone (AGAIN appendix B)."""

    variant: ClassVar[str]

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        prior: Prior | None = None,
        delta_lp: float = 0.1,
        update_rate: int = 250,
        reward_window: int = 10,
    ) -> None:
        """
        Args:
            low, high, seed, reward_range: as for every teacher; must match the prior's.
            prior: the first run's ``export_prior()`` (required).
            delta_lp: LP threshold delta_LP (0.1, on the normalised scale) of the C filter.
            update_rate: IN-T's episodes per GMM of C (250, the first run's fit rate).
            reward_window: IN-R's FIFO window size N. The paper gives none; the
                reference experiment scripts pass 10 (the class default of 50 is
                overridden on every run), so 10. Unused by IN-P and IN-T.
        """
        super().__init__(low, high, seed, reward_range)
        niches = load_niches(prior, self, delta_lp)
        self.curriculum = ExpertCurriculum(
            niches, self.variant, delta_lp, update_rate, reward_window
        )

    def curriculum_version(self) -> int:
        return self.curriculum.index  # only ever advances

    def _sample(self) -> np.ndarray:
        mixture = self.curriculum.current()
        if mixture is None:
            return self.space.uniform(self._rng)
        return mixture.sample_task(self._rng, self.space)[0]

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        self.curriculum.observe(reward, from_in=True)

    def curriculum_state(self) -> CurriculumState:
        mixture = self.curriculum.current()
        return CurriculumState(
            algorithm=self.name,
            episodes=self.episodes,
            fit_count=0,
            random_ratio=1.0 if mixture is None else 0.0,
            gaussians=() if mixture is None else gaussian_views(mixture),
            in_index=self.curriculum.index,
            in_length=len(self.curriculum),
            extra=self.curriculum.extra(),
        )

    def hyperparameters(self) -> dict[str, Any]:
        return self.curriculum.hyperparameters()

    def upgrade_hyperparameters(self, saved: dict[str, Any]) -> dict[str, Any]:
        return upgrade_in_hyperparameters(self.variant, saved)

    def _state(self) -> dict[str, Any]:
        return {"curriculum": self.curriculum.to_state()}

    def _restore(self, state: dict[str, Any]) -> None:
        self.curriculum.restore(state["curriculum"])


class INPoolTeacher(InferredNichesTeacher):
    """IN-P: every Gaussian of C pooled in one mixture (Alg. 3)."""

    name = "in-p"
    variant = "p"


class INTimeTeacher(InferredNichesTeacher):
    """IN-T: step through C every ``update_rate`` episodes (Alg. 2)."""

    name = "in-t"
    variant = "t"


class INRewardTeacher(InferredNichesTeacher):
    """IN-R: step through C when recent returns exceed the first run's (Alg. 4)."""

    name = "in-r"
    variant = "r"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        prior: Prior | None = None,
        delta_lp: float = 0.1,
        update_rate: int = 250,
        reward_window: int = 10,
        advance_on_tie: bool = False,
    ) -> None:
        """
        Args:
            advance_on_tie: also advance when the window mean equals R[i] (``>=``).
                False (the reference's ``>``); True only for students stored by
                releases that compared with ``>=``.
            The others: as for :class:`InferredNichesTeacher`.
        """
        super().__init__(low, high, seed, reward_range, prior, delta_lp, update_rate, reward_window)
        self.curriculum.advance_on_tie = bool(advance_on_tie)
