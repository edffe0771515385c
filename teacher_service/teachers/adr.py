"""ADR: Automatic Domain Randomization (OpenAI et al. 2019), as TeachMyAgent runs it.

The teacher keeps a sub-box of the task space, ``[cur_low, cur_high]``, which starts as
a single point (``initial_point``) and grows or shrinks one boundary at a time. A task
is drawn uniformly in the sub-box; then, with probability ``boundary_sampling_p``, one
dimension (chosen uniformly) is set to its lower or upper boundary (each with
probability 1/2). Every return of a task whose dimension i sits on a boundary of
dimension i goes into that boundary's queue; when a queue holds ``queue_len`` returns,
its mean decides: ``>= max_reward_threshold`` moves the boundary outward by
``step_size`` (not past the box), ``<= min_reward_threshold`` moves it inward (not past
the other boundary), and the queue is emptied either way.

This follows TeachMyAgent's ``teachers/algos/adr.py`` (class ``ADR``) and its benchmark's
command-line defaults (``run_utils/teacher_args_handler.py``) where they differ from the
class's; docs/teachers-in-detail.md ("ADR") lists each detail with its source. Points a
reader might not expect, all from that code:

- the reward thresholds and ``step_size`` are in the units the teacher is given:
  TeachMyAgent does not scale returns by default (``--scale_reward`` is off), so the
  thresholds are raw returns (0 and 180 on Stump Tracks) and the step is in raw task
  units (0.1). ``scale_reward=True`` maps returns and thresholds onto [0, 1] with the
  classroom's reward range, as TeachMyAgent's ``scale_reward`` does;
- a dimension is only boundary-sampled if at least one of its boundaries can still
  move (is not on the box); when one can, the lower or upper one is picked with
  probability 1/2 even if that one is already on the box (``is_min_max_capped.all()``);
- a task counts for a boundary when it equals it exactly (``task[i] == cur_min``), so
  while the sub-box is a point every episode fills every queue;
- the uniform draw in the sub-box comes from a stream restarted from the seed every
  time a boundary moves (the reference re-creates and re-seeds its ``gym`` Box);
- the boundaries are float32 numbers (the reference's ``cur_mins``/``cur_maxs`` are
  float32 arrays), so a task on a boundary is the number the reference would propose.
  It matters where cell edges are multiples of the step, as on the toy student: six
  steps of 0.1 from 0 make 0.6 in float64, in the toy's height cell 1
  (0.6 / 3 * 10 = 1.9999999999999998), but 0.6000000238 in float32, in cell 2; with
  float64 boundaries the toy's ADR scores were about a point lower. They are kept
  inside the box (the reference can round a bound that is not a float32 number just
  past it).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np

from teacher_service.teachers.base import CurriculumState, Teacher
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = ["STUMP_TRACKS_INITIAL_POINT", "ADRTeacher"]

STUMP_TRACKS_INITIAL_POINT = (0.0, 1.0)
"""TeachMyAgent's initial task on Stump Tracks (``environment_args_handler.py``): the
mean of its ``initial_dist``, stump height 0 and the widest spacing, in unit-box
coordinates."""

_BOX_STREAM = 0xAD12
"""Spawn key of the sub-box's uniform stream (restarted at every boundary move)."""


class ADRTeacher(Teacher):
    """A growing sub-box, probed at its boundaries (TeachMyAgent's ADR)."""

    name = "adr"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        step_size: float = 0.1,
        max_reward_threshold: float = 180.0,
        min_reward_threshold: float = 0.0,
        boundary_sampling_p: float = 0.7,
        queue_len: int = 10,
        initial_point: Sequence[float] | None = None,
        scale_reward: bool = False,
    ) -> None:
        """
        Args:
            step_size: how far a boundary moves, in task units (0.1, the benchmark's).
            max_reward_threshold: a full queue whose mean return is at least this moves
                its boundary outward (180: the benchmark's, in raw Stump Tracks returns).
            min_reward_threshold: a full queue whose mean is at most this moves its
                boundary inward (0, the benchmark's).
            boundary_sampling_p: probability of setting one dimension of a task to a
                boundary (0.7, the benchmark's; the class default is 0.5).
            queue_len: returns per boundary queue before it decides (10).
            initial_point: the first task, in unit-box coordinates. None: Stump Tracks'
                (0, 1) (height 0, widest spacing; what the benchmark passes) on a 2-D
                space, otherwise a point drawn uniformly in the box (the reference's
                rule without an initial distribution).
            scale_reward: compare returns mapped onto [0, 1] by ``reward_range`` with
                thresholds mapped the same way (TeachMyAgent's ``--scale_reward``);
                False (its default) compares raw returns with raw thresholds.
        """
        super().__init__(low, high, seed, reward_range)
        if not float(step_size) > 0:
            raise ValueError(f"step_size must be > 0, got {step_size}")
        if not 0.0 <= float(boundary_sampling_p) <= 1.0:
            raise ValueError(
                f"boundary_sampling_p must be a probability in [0, 1], got {boundary_sampling_p}"
            )
        if int(queue_len) < 1:
            raise ValueError(f"queue_len must be >= 1, got {queue_len}")
        self.step_size = float(step_size)
        self.max_reward_threshold = self.reward_range.validate(max_reward_threshold)
        self.min_reward_threshold = self.reward_range.validate(min_reward_threshold)
        if self.min_reward_threshold > self.max_reward_threshold:
            raise ValueError(
                f"min_reward_threshold ({min_reward_threshold}) must not exceed "
                f"max_reward_threshold ({max_reward_threshold})"
            )
        self.boundary_sampling_p = float(boundary_sampling_p)
        self.queue_len = int(queue_len)
        self.scale_reward = bool(scale_reward)
        self.initial_point = self._initial_point(initial_point)
        """The first task in unit-box coordinates (drawn when the setting is None)."""
        self.initial_point_setting = None if initial_point is None else self.initial_point.tolist()
        start = self.space.denormalise(self.initial_point)
        start = np.array([self._stored(x, i) for i, x in enumerate(start.tolist())])
        self.cur_low = start.copy()
        self.cur_high = start.copy()
        self.min_queues: list[list[float]] = [[] for _ in range(self.space.dim)]
        self.max_queues: list[list[float]] = [[] for _ in range(self.space.dim)]
        self.moves = 0
        """Updates that moved a boundary (the curriculum's version)."""
        self._box_rng = self._fresh_box_rng()

    def _initial_point(self, value: Sequence[float] | None) -> np.ndarray:
        if value is None:
            if self.space.dim == 2:
                return np.array(STUMP_TRACKS_INITIAL_POINT)
            # The reference's create_dist_from_bounds(subspace=True): a uniform mean.
            return self._rng.random(self.space.dim)
        point = np.asarray(value, dtype=np.float64).reshape(-1)
        if point.size != self.space.dim or not np.all((point >= 0) & (point <= 1)):
            raise ValueError(
                f"initial_point must be {self.space.dim} numbers in [0, 1], got {value}"
            )
        return point

    def _stored(self, value: float, i: int) -> float:
        """A boundary as the reference stores it: in a float32 array (the step itself is
        float64 arithmetic, as numpy 1 did it), kept inside the box."""
        return min(
            max(float(np.float32(value)), float(self.space.low[i])), float(self.space.high[i])
        )

    def _fresh_box_rng(self) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(_BOX_STREAM,)))

    @property
    def thresholds(self) -> tuple[float, float]:
        """(min, max) reward thresholds in the units returns are compared in."""
        if self.scale_reward:
            return (
                self.reward_range.normalise(self.min_reward_threshold),
                self.reward_range.normalise(self.max_reward_threshold),
            )
        return self.min_reward_threshold, self.max_reward_threshold

    def curriculum_version(self) -> int:
        return self.moves

    def _sample(self) -> np.ndarray:
        unit = self._box_rng.random(self.space.dim)
        task = self.cur_low + unit * (self.cur_high - self.cur_low)
        if self._rng.random() < self.boundary_sampling_p:
            i = int(self._rng.integers(self.space.dim))
            low_capped = self.cur_low[i] == self.space.low[i]
            high_capped = self.cur_high[i] == self.space.high[i]
            # As the reference: unless both are capped, either boundary, 1/2 each.
            if not (low_capped and high_capped):
                task[i] = self.cur_low[i] if self._rng.random() < 0.5 else self.cur_high[i]
        return task

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        value = reward if self.scale_reward else raw_reward
        low_threshold, high_threshold = self.thresholds
        before = (self.cur_low.copy(), self.cur_high.copy())
        box_low, box_high = self.space.low, self.space.high
        for i in range(self.space.dim):
            on_low, on_high = task[i] == self.cur_low[i], task[i] == self.cur_high[i]
            if on_low:
                queue = self.min_queues[i]
                queue.append(value)
                if len(queue) == self.queue_len:
                    mean = float(np.mean(queue))
                    if mean >= high_threshold:  # inflate: the lower boundary goes down
                        moved = max(self.cur_low[i] - self.step_size, box_low[i])
                        self.cur_low[i] = self._stored(moved, i)
                    elif mean <= low_threshold:  # deflate: it goes up
                        moved = min(self.cur_low[i] + self.step_size, self.cur_high[i])
                        self.cur_low[i] = self._stored(moved, i)
                    self.min_queues[i] = []
            if on_high:
                queue = self.max_queues[i]
                queue.append(value)
                if len(queue) == self.queue_len:
                    mean = float(np.mean(queue))
                    if mean >= high_threshold:
                        moved = min(self.cur_high[i] + self.step_size, box_high[i])
                        self.cur_high[i] = self._stored(moved, i)
                    elif mean <= low_threshold:
                        moved = max(self.cur_high[i] - self.step_size, self.cur_low[i])
                        self.cur_high[i] = self._stored(moved, i)
                    self.max_queues[i] = []
        if not (
            np.array_equal(before[0], self.cur_low) and np.array_equal(before[1], self.cur_high)
        ):
            self.moves += 1
            self._box_rng = self._fresh_box_rng()

    def curriculum_state(self) -> CurriculumState:
        extra = {"boundary_moves": float(self.moves)}
        for i in range(self.space.dim):
            extra[f"low_{i}"] = float(self.cur_low[i])
            extra[f"high_{i}"] = float(self.cur_high[i])
        whole = np.array_equal(self.cur_low, self.space.low) and np.array_equal(
            self.cur_high, self.space.high
        )
        return CurriculumState(
            self.name,
            self.episodes,
            fit_count=0,
            random_ratio=1.0 if whole else 0.0,
            in_index=self.moves,
            extra=extra,
        )

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "step_size": self.step_size,
            "max_reward_threshold": self.max_reward_threshold,
            "min_reward_threshold": self.min_reward_threshold,
            "boundary_sampling_p": self.boundary_sampling_p,
            "queue_len": self.queue_len,
            "initial_point": self.initial_point_setting,
            "scale_reward": self.scale_reward,
        }

    def _state(self) -> dict[str, Any]:
        return {
            "initial_point": self.initial_point.copy(),
            "cur_low": self.cur_low.copy(),
            "cur_high": self.cur_high.copy(),
            "min_queues": [np.array(q, dtype=np.float64) for q in self.min_queues],
            "max_queues": [np.array(q, dtype=np.float64) for q in self.max_queues],
            "moves": self.moves,
            "box_rng": copy.deepcopy(self._box_rng.bit_generator.state),
        }

    def _restore(self, state: dict[str, Any]) -> None:
        dim = self.space.dim
        point = np.asarray(state["initial_point"], dtype=np.float64).reshape(-1)
        cur_low = np.array(state["cur_low"], dtype=np.float64).reshape(-1)
        cur_high = np.array(state["cur_high"], dtype=np.float64).reshape(-1)
        if point.size != dim or cur_low.size != dim or cur_high.size != dim:
            raise ValueError(f"ADR bounds must have {dim} dimensions")
        inside = np.all(self.space.low <= cur_low) and np.all(cur_high <= self.space.high)
        if not (inside and np.all(cur_low <= cur_high)):
            raise ValueError(f"ADR sub-box [{cur_low}, {cur_high}] is not inside the task box")
        queues = []
        for key in ("min_queues", "max_queues"):
            stored = list(state[key])
            if len(stored) != dim:
                raise ValueError(f"ADR {key} must hold {dim} queues, got {len(stored)}")
            parsed = [np.asarray(q, dtype=np.float64).reshape(-1).tolist() for q in stored]
            if any(len(q) >= self.queue_len for q in parsed):
                raise ValueError(f"ADR {key} longer than queue_len ({self.queue_len})")
            queues.append(parsed)
        moves = int(state["moves"])
        if moves < 0:
            raise ValueError(f"ADR boundary moves must be >= 0, got {moves}")
        box_rng = np.random.default_rng()
        box_rng.bit_generator.state = copy.deepcopy(state["box_rng"])
        self.initial_point = point
        self.cur_low, self.cur_high = cur_low, cur_high
        self.min_queues, self.max_queues = queues
        self.moves = moves
        self._box_rng = box_rng
