"""Oracle: a hand-made curriculum from the easiest to the hardest corner (AGAIN appendix C).

A Gaussian with std ``std`` (in the box normalised to [0, 1] per dimension) starts at the
easiest corner (Stump Tracks: low stumps, wide spacing) and moves in ``n_steps`` equal
steps toward the hardest (tall stumps, narrow spacing). It moves one step whenever the
mean raw return over the last ``window`` proposed tasks exceeds ``reward_threshold``
(230, "a reasonably efficient walking gait"); the window is then cleared, as in IN-R,
which the paper says the Oracle closely mirrors.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from teacher_service.teachers.base import CurriculumState, GaussianView, Teacher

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
        reward_range: Sequence[float] = (-150.0, 350.0),
        std: float = 0.05,
        n_steps: int = 50,
        window: int = 50,
        reward_threshold: float = 230.0,
        easy_corner: Sequence[float] | None = None,
        hard_corner: Sequence[float] | None = None,
    ) -> None:
        """
        Args:
            std: standard deviation of the Gaussian in unit-box coordinates (0.05).
            n_steps: number of equal steps from the easy to the hard corner (50).
            window: number of recent returns averaged before each move (50).
            reward_threshold: raw mean return that triggers a move (230).
            easy_corner, hard_corner: start and end points in unit-box coordinates;
                default to Stump Tracks' (0, 1) and (1, 0) for a 2-D space and must be
                given for any other dimension.
        """
        super().__init__(low, high, seed, reward_range)
        if not float(std) > 0:
            raise ValueError(f"std must be > 0, got {std}")
        if int(n_steps) < 1 or int(window) < 1:
            raise ValueError(f"n_steps and window must be >= 1, got {n_steps}, {window}")
        self.std = float(std)
        self.n_steps = int(n_steps)
        self.window_size = int(window)
        self.reward_threshold = self.reward_range.validate(reward_threshold)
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
            raise ValueError(f"{name} must be {self.space.dim} numbers in [0, 1], got {value}")
        return corner

    def unit_mean(self) -> np.ndarray:
        fraction = self.step / self.n_steps
        return self.easy_corner + fraction * (self.hard_corner - self.easy_corner)

    def _sample(self) -> np.ndarray:
        unit = self.unit_mean() + self.std * self._rng.standard_normal(self.space.dim)
        return self.space.denormalise(np.clip(unit, 0.0, 1.0))

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        self.window.append(raw_reward)
        full = len(self.window) == self.window_size
        if full and self.step < self.n_steps and np.mean(self.window) > self.reward_threshold:
            self.step += 1
            self.window.clear()

    def curriculum_state(self) -> CurriculumState:
        mean = self.space.denormalise(self.unit_mean())
        covariance = np.diag((self.std * self.space.width) ** 2)
        view = GaussianView(
            weight=1.0,
            mean=tuple(float(x) for x in mean),
            covariance=tuple(tuple(float(x) for x in row) for row in covariance),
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
            "std": self.std,
            "n_steps": self.n_steps,
            "window": self.window_size,
            "reward_threshold": self.reward_threshold,
            "easy_corner": self.easy_corner.tolist(),
            "hard_corner": self.hard_corner.tolist(),
        }

    def _state(self) -> dict[str, Any]:
        return {"step": self.step, "window": np.array(self.window, dtype=np.float64)}

    def _restore(self, state: dict[str, Any]) -> None:
        step = int(state["step"])
        if not 0 <= step <= self.n_steps:
            raise ValueError(f"oracle step {step} out of range 0..{self.n_steps}")
        window = np.asarray(state["window"], dtype=np.float64).reshape(-1)
        self.step = step
        self.window = deque(window.tolist(), maxlen=self.window_size)
