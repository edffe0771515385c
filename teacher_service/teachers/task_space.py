"""The task box and the reward range every teacher works in.

A task is a point of the box ``[low, high]`` (for Stump Tracks: stump height in [0, 3]
and spacing in [0, 6], paper Sec. 4). Returns are normalised to [0, 1] with the
experiment's reward range before any learning-progress computation (AGAIN appendix B:
"the LP dimension is normalized between 0 and 1, which requires to choose an approximate
potential reward range, set to [-150, 350]").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["PAPER_REWARD_RANGE", "RewardRange", "TaskSpace"]

PAPER_REWARD_RANGE = (-150.0, 350.0)
"""The walker's approximate return range in the AGAIN paper (appendix B, quoted above):
the default reward range of every teacher and classroom, and the walker students' range."""

# Tasks a hair outside the box (float round-off from a client) are accepted and clipped.
_BOX_TOLERANCE = 1e-9
# One task computed on two CPUs (see TaskSpace.same_task_up_to_rounding).
_SAME_TASK_TOLERANCE = 1e-9


@dataclass(frozen=True, eq=False)
class TaskSpace:
    """An axis-aligned box of task parameters."""

    low: np.ndarray
    """Lower corner, one float per task dimension."""
    high: np.ndarray
    """Upper corner; strictly greater than ``low`` in every dimension."""

    @classmethod
    def from_bounds(cls, low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray):
        low_arr = np.array(low, dtype=np.float64).reshape(-1)
        high_arr = np.array(high, dtype=np.float64).reshape(-1)
        if low_arr.size == 0:
            raise ValueError("task space needs at least one dimension (low is empty)")
        if low_arr.shape != high_arr.shape:
            raise ValueError(
                f"task space low has {low_arr.size} dimensions but high has {high_arr.size}"
            )
        if not (np.all(np.isfinite(low_arr)) and np.all(np.isfinite(high_arr))):
            raise ValueError(f"task space bounds must be finite, got low={low_arr} high={high_arr}")
        if np.any(low_arr >= high_arr):
            bad = int(np.argmax(low_arr >= high_arr))
            raise ValueError(
                f"task space needs low < high in every dimension; dimension {bad} has "
                f"low={low_arr[bad]} >= high={high_arr[bad]}"
            )
        with np.errstate(over="ignore"):
            width = high_arr - low_arr
        if not np.all(np.isfinite(width)):
            bad = int(np.argmax(~np.isfinite(width)))
            raise ValueError(
                f"task space dimension {bad} is too wide: high - low overflows "
                f"(low={low_arr[bad]}, high={high_arr[bad]})"
            )
        low_arr.setflags(write=False)
        high_arr.setflags(write=False)
        return cls(low_arr, high_arr)

    @property
    def dim(self) -> int:
        return int(self.low.size)

    @cached_property
    def width(self) -> np.ndarray:
        width = self.high - self.low
        width.setflags(write=False)
        return width

    def same_as(
        self, low: Sequence[float] | np.ndarray, high: Sequence[float] | np.ndarray
    ) -> bool:
        other_low = np.asarray(low, dtype=np.float64).reshape(-1)
        other_high = np.asarray(high, dtype=np.float64).reshape(-1)
        return (
            other_low.shape == self.low.shape
            and other_high.shape == self.high.shape
            and bool(np.allclose(other_low, self.low) and np.allclose(other_high, self.high))
        )

    def same_task_up_to_rounding(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether tasks ``a`` and ``b`` are one task computed on two kinds of CPU.

        A teacher draws the same random numbers everywhere (numpy's generators are
        integer arithmetic), but turns them into a task through BLAS and numpy's SIMD
        kernels, whose last bits depend on the CPU (docs/durability.md, "Across CPUs").
        Those differ by about 1e-13 of the box; a different draw differs by a sizeable
        part of it. The tolerance, 1e-9 of each dimension's width, tells them apart.
        """
        if a.shape != b.shape:
            return False
        return bool(np.all(np.abs(a - b) <= _SAME_TASK_TOLERANCE * self.width))

    def uniform(self, rng: np.random.Generator) -> np.ndarray:
        # Bit-identical to rng.uniform(low, high) (both compute low + width * U[0, 1)
        # from the same doubles), without its broadcasting overhead (~7x slower).
        return self.low + self.width * rng.random(self.dim)

    def clip(self, task: np.ndarray) -> np.ndarray:
        # np.clip's Python wrapper costs more than the clipping of a few numbers.
        return np.minimum(np.maximum(task, self.low), self.high)

    def normalise(self, task: np.ndarray) -> np.ndarray:
        """Map the box onto [0, 1]^d."""
        return (task - self.low) / self.width

    def denormalise(self, unit_task: np.ndarray) -> np.ndarray:
        return self.low + unit_task * self.width

    def validate_task(self, task: object) -> np.ndarray:
        """Return ``task`` as a float64 vector inside the box, or raise ``ValueError``.

        Runs on every report the service receives, so the per-dimension checks use
        Python floats: for a handful of dimensions that is several times cheaper than
        numpy's per-call overhead.
        """
        try:
            arr = np.asarray(task, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"task must be a vector of {self.dim} numbers: {error}") from None
        if arr.ndim != 1 or arr.size != self.dim:
            raise ValueError(
                f"task must have {self.dim} dimensions (shape ({self.dim},)), got shape {arr.shape}"
            )
        values = arr.tolist()
        clipped = []
        for value, low, high, slack in zip(values, *self._bounds, strict=True):
            if not math.isfinite(value):
                raise ValueError(f"task must be finite, got {values}")
            if value < low - slack or value > high + slack:
                raise ValueError(
                    f"task {values} is outside the task space "
                    f"[{self.low.tolist()}, {self.high.tolist()}]"
                )
            clipped.append(low if value < low else high if value > high else value)
        return np.array(clipped, dtype=np.float64)

    @cached_property
    def _bounds(self) -> tuple[list[float], list[float], list[float]]:
        """low, high and the round-off slack per dimension, as Python floats."""
        return self.low.tolist(), self.high.tolist(), (_BOX_TOLERANCE * self.width).tolist()

    def to_dict(self) -> dict[str, list[float]]:
        return {"low": self.low.tolist(), "high": self.high.tolist()}


@dataclass(frozen=True)
class RewardRange:
    """The approximate range of episodic returns, used to normalise them to [0, 1]."""

    low: float
    """Return mapped to 0 (lower returns are clipped)."""
    high: float
    """Return mapped to 1 (higher returns are clipped)."""

    @classmethod
    def from_pair(cls, reward_range: Sequence[float]) -> RewardRange:
        try:
            low, high = (float(x) for x in reward_range)
        except (TypeError, ValueError):
            raise ValueError(
                f"reward_range must be a pair (low, high) of numbers, got {reward_range!r}"
            ) from None
        if not (math.isfinite(low) and math.isfinite(high)) or low >= high:
            raise ValueError(f"reward_range needs finite low < high, got ({low}, {high})")
        if not math.isfinite(high - low):
            raise ValueError(f"reward_range is too wide: high - low overflows ({low}, {high})")
        return cls(low, high)

    def validate(self, reward: object) -> float:
        """Return ``reward`` as a finite float, or raise ``ValueError``."""
        if isinstance(reward, bool) or not isinstance(reward, int | float | np.number):
            raise ValueError(f"reward must be a real number, got {type(reward).__name__}")
        value = float(reward)
        if not math.isfinite(value):
            raise ValueError(f"reward must be finite, got {value}")
        return value

    def normalise(self, reward: float) -> float:
        unit = (reward - self.low) / (self.high - self.low)
        return min(1.0, max(0.0, unit))

    def normalise_all(self, rewards: np.ndarray) -> np.ndarray:
        """:meth:`normalise` of each value, bit for bit (the same IEEE operations; ``+ 0.0``
        turns the -0.0 that ``np.clip`` keeps into the 0.0 that ``max`` returns), at numpy
        speed: a profile of 10**6 returns took seconds one call at a time (issue 26)."""
        values = np.asarray(rewards, dtype=np.float64)
        span = self.high - self.low
        if values.size and float(np.abs(values).max()) + abs(self.low) > 1e300 * min(1.0, span):
            with np.errstate(over="ignore"):  # as the float arithmetic: inf, then clipped
                unit = (values - self.low) / span
        else:  # no overflow possible (np.errstate costs more than the arithmetic)
            unit = (values - self.low) / span
        return np.clip(unit, 0.0, 1.0) + 0.0

    def to_list(self) -> list[float]:
        return [self.low, self.high]
