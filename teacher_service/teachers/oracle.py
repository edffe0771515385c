"""Oracle: a hand-made curriculum from the easiest to the hardest corner (AGAIN appendix C).

The paper describes a Gaussian "with std 0.05" that moves from the easiest corner (Stump
Tracks: low stumps, wide spacing) toward the hardest (tall stumps, narrow spacing) each
time the mean return of recent tasks reaches 230. Where the paper is loose, this follows
the code behind its numbers (flowersteam/meta-acl ``teachDRL/teachers/algos/
oracle_teacher.py``, ``GaussianOracleTeacher``):

- the covariance is ``diag(variance)`` in raw task units with ``variance = 0.05`` (the
  reference passes its ``std=0.05`` as the covariance's diagonal), so the standard
  deviation is about 0.224 on every dimension whatever the box;
- the means are ``n_steps + 1 = 50`` points spaced evenly from the easy to the hard
  corner, both included (``np.linspace(..., 50)`` there);
- every raw return goes into a window of the last ``window`` (50) returns (a sliding
  deque); when it is full and its mean is ``>= reward_threshold`` (230; the toy student
  passes its own mastery level), the mean moves one position (it stays on the last one)
  and the window is cleared, also on the last position;
- a draw is clipped to the box.

``std`` (unit-box coordinates) selects the geometry of releases before that check: a
standard deviation of ``std`` times the box width per dimension, drawn and clipped in
the unit box. Those releases also advanced on ``>`` (``advance_on_tie=False``) and had
51 positions (``n_steps=50``); students stored by them are pinned to those values, so
they draw the same tasks as before (only the window after the last move differs: it is
now cleared there too, which changes no task).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from teacher_service.errors import shown
from teacher_service.teachers.base import CurriculumState, GaussianView, Teacher
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = ["OracleTeacher"]

# Stump Tracks (height, spacing): easy = (0, 1), hard = (1, 0) in unit coordinates.
_STUMP_TRACKS_EASY = (0.0, 1.0)
_STUMP_TRACKS_HARD = (1.0, 0.0)


class OracleTeacher(Teacher):
    """Expert curriculum along the diagonal from ``easy_corner`` to ``hard_corner``."""

    name = "oracle"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        variance: float = 0.05,
        std: float | None = None,
        n_steps: int = 49,
        window: int = 50,
        reward_threshold: float = 230.0,
        advance_on_tie: bool = True,
        easy_corner: Sequence[float] | None = None,
        hard_corner: Sequence[float] | None = None,
    ) -> None:
        """
        Args:
            variance: diagonal of the Gaussian's covariance in raw task units (0.05, the
                reference's; a standard deviation of about 0.224).
            std: if given, a standard deviation in unit-box coordinates instead (the
                geometry of earlier releases; ``variance`` is then unused).
            n_steps: steps from the easy to the hard corner: ``n_steps + 1`` means, both
                corners included (49: the reference's 50 means).
            window: number of recent raw returns averaged before each move (50).
            reward_threshold: raw mean return that triggers a move (230).
            advance_on_tie: move when the mean equals the threshold too (``>=``, the
                reference's); False moves on ``>`` only, as earlier releases did.
            easy_corner, hard_corner: start and end points in unit-box coordinates;
                default to Stump Tracks' (0, 1) and (1, 0) for a 2-D space and must be
                given for any other dimension.
        """
        super().__init__(low, high, seed, reward_range)
        if not float(variance) > 0:
            raise ValueError(f"variance must be > 0, got {variance}")
        if std is not None and not float(std) > 0:
            raise ValueError(f"std must be > 0, got {std}")
        if int(n_steps) < 1 or int(window) < 1:
            raise ValueError(f"n_steps and window must be >= 1, got {n_steps}, {window}")
        self.variance = float(variance)
        self.std = None if std is None else float(std)
        self.n_steps = int(n_steps)
        self.window_size = int(window)
        self.reward_threshold = self.reward_range.validate(reward_threshold)
        self.advance_on_tie = bool(advance_on_tie)
        self.easy_corner = self._corner("easy_corner", easy_corner, _STUMP_TRACKS_EASY)
        self.hard_corner = self._corner("hard_corner", hard_corner, _STUMP_TRACKS_HARD)
        self.step = 0
        self.window: deque[float] = deque(maxlen=self.window_size)

    def _corner(self, name: str, value: Sequence[float] | None, default: tuple) -> np.ndarray:
        if value is None:
            if self.space.dim != 2:
                raise ValueError(
                    f"oracle needs {name} (unit-box coordinates) for a "
                    f"{self.space.dim}-D task space; the default is Stump Tracks' 2-D corner"
                )
            value = default
        corner = np.asarray(value, dtype=np.float64).reshape(-1)
        if corner.size != self.space.dim or np.any((corner < 0) | (corner > 1)):
            raise ValueError(
                f"{name} must be {self.space.dim} numbers in [0, 1], got {shown(corner.tolist())}"
            )
        return corner

    def unit_mean(self) -> np.ndarray:
        fraction = self.step / self.n_steps
        return self.easy_corner + fraction * (self.hard_corner - self.easy_corner)

    def curriculum_version(self) -> int:
        return self.step  # only ever moves toward the hard corner

    def _sample(self) -> np.ndarray:
        noise = self._rng.standard_normal(self.space.dim)
        if self.std is not None:  # the earlier releases' unit-box geometry, bit for bit
            unit = self.unit_mean() + self.std * noise
            return self.space.denormalise(np.clip(unit, 0.0, 1.0))
        mean = self.space.denormalise(self.unit_mean())
        return self.space.clip(mean + np.sqrt(self.variance) * noise)

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        self.window.append(raw_reward)
        if len(self.window) < self.window_size:
            return
        mean = float(np.mean(self.window))
        threshold = self.reward_threshold
        if (mean >= threshold) if self.advance_on_tie else (mean > threshold):
            self.step = min(self.step + 1, self.n_steps)  # stays on the last position
            self.window.clear()

    def covariance(self) -> np.ndarray:
        """The Gaussian's covariance in task coordinates."""
        if self.std is not None:
            return np.diag((self.std * self.space.width) ** 2)
        return np.diag(np.full(self.space.dim, self.variance))

    def curriculum_state(self) -> CurriculumState:
        mean = self.space.denormalise(self.unit_mean())
        view = GaussianView(
            weight=1.0,
            mean=tuple(float(x) for x in mean),
            covariance=tuple(tuple(float(x) for x in row) for row in self.covariance()),
            alp=0.0,
            source="oracle",
        )
        return CurriculumState(
            self.name,
            self.episodes,
            fit_count=0,
            random_ratio=0.0,
            gaussians=(view,),
            in_index=self.step,
            in_length=self.n_steps + 1,
            extra={"window_mean": float(np.mean(self.window)) if self.window else float("nan")},
        )

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "variance": self.variance,
            "std": self.std,
            "n_steps": self.n_steps,
            "window": self.window_size,
            "reward_threshold": self.reward_threshold,
            "advance_on_tie": self.advance_on_tie,
            "easy_corner": self.easy_corner.tolist(),
            "hard_corner": self.hard_corner.tolist(),
        }

    def upgrade_hyperparameters(self, saved: dict[str, Any]) -> dict[str, Any]:
        if "variance" in saved:
            return saved
        # Saved before the reference check: unit-box std, moves on ">".
        return {"variance": 0.05, "advance_on_tie": False, **saved}

    def _state(self) -> dict[str, Any]:
        return {"step": self.step, "window": np.array(self.window, dtype=np.float64)}

    def _restore(self, state: dict[str, Any]) -> None:
        step = int(state["step"])
        if not 0 <= step <= self.n_steps:
            raise ValueError(f"oracle step {step} out of range 0..{self.n_steps}")
        window = np.asarray(state["window"], dtype=np.float64).reshape(-1)
        self.step = step
        self.window = deque(window.tolist(), maxlen=self.window_size)
