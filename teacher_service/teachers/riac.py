"""RIAC: Robust Intelligent Adaptive Curiosity (Baranes & Oudeyer 2009), as TeachMyAgent
runs it.

The task box is split recursively into regions, a binary tree. Every (task, return)
goes to each region that contains the task; a leaf holding more than
``max_region_size`` of them is split in two. A split tries ``nb_split_attempts`` cuts,
each along a random dimension at a random position; a cut is redrawn until both halves
hold at least ``min_region_size`` of the parent's points, and it counts only if both
halves are at least ``min_dims_range_ratio`` of the box wide on every dimension. The
valid cut with the largest difference of the halves' learning progress wins; if none
is valid, the oldest ``discard_ratio`` of the leaf's points are dropped instead. A
region's learning progress (ALP) is the absolute difference of the mean return of the
older and the newer half of its last ``alp_window_size`` returns.

Tasks: with probability 0.7 uniform in a region picked proportionally to its ALP
(every region of the tree, not only leaves; uniformly if all ALPs are 0); 0.2 uniform
in the box; 0.1 the lowest-return task of an ALP-picked region, moved by Gaussian noise
of standard deviation 0.1 (task units) and clipped to 1e-5 inside that region.

This follows TeachMyAgent's ``teachers/algos/riac.py`` (class ``RIAC``) and its
benchmark's command-line defaults (``run_utils/teacher_args_handler.py``: regions of 150,
75 split attempts, a minimum width of 0.1; the class defaults are 200, 50 and 1/6).
Where that code does something the description above does not suggest, this does it
too (docs/teachers-in-detail.md, "RIAC", lists each with its line):

- a split's score is ``len(sub_reg1) * len(sub_reg2) * |ALP1 - ALP2|`` where each
  ``sub_reg`` is the pair (returns, tasks), so the sizes are always 2: the score is the
  ALP difference alone, and ties go to the later cut (``>=``);
- the two new regions start with the ALPs of the *last* cut tried, not the chosen one,
  until a task falls into them;
- a region whose split failed keeps all its later points (its bounded deque is replaced
  by an unbounded one); the others keep their last ``max_region_size + 1``;
- the tree is a list of regions in creation order (treelib's ``all_nodes()`` order),
  without treelib.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import islice
from typing import Any

import numpy as np

from teacher_service.teachers.base import CurriculumState, Teacher
from teacher_service.teachers.task_space import PAPER_REWARD_RANGE

__all__ = ["MAX_CUT_DRAWS", "RIACTeacher", "Region"]

RANDOM_TASK_MODE = 0.3
"""Draws below this (and above :data:`MUTATION_MODE`) give a uniform task in the box."""
MUTATION_MODE = 0.1
"""Draws below this mutate the worst task of an ALP-picked region."""
MUTATION_STD = 0.1
"""Standard deviation of that mutation, in task units (the reference's)."""
MUTATION_MARGIN = 1e-5
"""A mutated task is clipped this far inside its region (the reference's epsilon)."""
MAX_CUT_DRAWS = 10_000
"""Draws of one cut before the attempt gives up: the reference redraws for ever, which
never ends when no cut can leave ``min_region_size`` points on both sides."""


@dataclass
class Region:
    """A sub-box of the task space and the (task, return) pairs that fell in it."""

    low: np.ndarray
    high: np.ndarray
    parent: int | None
    capacity: int | None
    """Pairs kept (the oldest dropped beyond it); None after a failed split."""
    rewards: deque[float] = field(default_factory=deque)
    tasks: deque[np.ndarray] = field(default_factory=deque)
    alp: float = 0.0
    children: list[int] = field(default_factory=list)

    _bounds: list[tuple[float, float]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rewards = deque(self.rewards, maxlen=self.capacity)
        self.tasks = deque(self.tasks, maxlen=self.capacity)
        # Python floats: numpy's per-call cost dominates on a handful of numbers.
        self._bounds = list(zip(self.low.tolist(), self.high.tolist(), strict=True))

    def contains(self, task: list[float]) -> bool:
        """Whether ``task`` (its coordinates as floats) lies in the box, faces included."""
        return all(low <= x <= high for x, (low, high) in zip(task, self._bounds, strict=True))

    def to_state(self) -> dict[str, Any]:
        dim = self.low.size
        return {
            "low": self.low.copy(),
            "high": self.high.copy(),
            "parent": -1 if self.parent is None else self.parent,
            "capacity": -1 if self.capacity is None else self.capacity,
            "rewards": np.array(self.rewards, dtype=np.float64),
            "tasks": np.array(self.tasks, dtype=np.float64).reshape(-1, dim),
            "alp": self.alp,
        }


class RIACTeacher(Teacher):
    """A tree of regions split where learning progress differs (TeachMyAgent's RIAC)."""

    name = "riac"

    def __init__(
        self,
        low: Sequence[float] | np.ndarray,
        high: Sequence[float] | np.ndarray,
        seed: int,
        reward_range: Sequence[float] = PAPER_REWARD_RANGE,
        max_region_size: int = 150,
        alp_window_size: int | None = None,
        nb_split_attempts: int = 75,
        min_region_size: int | None = None,
        min_dims_range_ratio: float = 0.1,
        discard_ratio: float = 0.25,
        scale_reward: bool = False,
    ) -> None:
        """
        Args:
            max_region_size: pairs a leaf holds before it splits (150, the benchmark's;
                the class default is 200).
            alp_window_size: returns a region's ALP is computed on (None: max_region_size).
            nb_split_attempts: cuts tried per split (75, the benchmark's; class: 50).
            min_region_size: pairs each half must get from its parent (None:
                max_region_size / 20, the reference's rule).
            min_dims_range_ratio: the least width of a half on every dimension, as a
                fraction of the box's (0.1, the benchmark's; class: 1/6).
            discard_ratio: fraction of a leaf's oldest pairs dropped when no cut is
                valid (1/4).
            scale_reward: compute ALPs on returns mapped onto [0, 1] by ``reward_range``
                (TeachMyAgent's ``--scale_reward``); False (its default): raw returns.
        """
        super().__init__(low, high, seed, reward_range)
        if int(max_region_size) < 2:
            raise ValueError(f"max_region_size must be >= 2, got {max_region_size}")
        if alp_window_size is not None and int(alp_window_size) < 2:
            raise ValueError(f"alp_window_size must be >= 2 or None, got {alp_window_size}")
        if int(nb_split_attempts) < 1:
            raise ValueError(f"nb_split_attempts must be >= 1, got {nb_split_attempts}")
        if not 0.0 <= float(min_dims_range_ratio) <= 1.0:
            raise ValueError(f"min_dims_range_ratio must be in [0, 1], got {min_dims_range_ratio}")
        self.max_region_size = int(max_region_size)
        self.alp_window_setting = None if alp_window_size is None else int(alp_window_size)
        self.alp_window = self.alp_window_setting or self.max_region_size
        self.nb_split_attempts = int(nb_split_attempts)
        self.min_region_setting = None if min_region_size is None else int(min_region_size)
        self.min_region_size: float = (
            self.max_region_size / 20 if min_region_size is None else int(min_region_size)
        )
        if not 0 <= self.min_region_size or 2 * self.min_region_size > self.max_region_size + 1:
            raise ValueError(
                f"min_region_size ({min_region_size}) must be >= 0 and leave both halves "
                f"of a full region ({self.max_region_size + 1} pairs) that many"
            )
        self.min_dims_range_ratio = float(min_dims_range_ratio)
        self.discard_ratio = float(discard_ratio)
        self.discarded = int(self.max_region_size * self.discard_ratio)
        if not 0.0 < self.discard_ratio <= 1.0 or self.discarded < 1:
            raise ValueError(
                f"discard_ratio ({discard_ratio}) must be in (0, 1] and drop at least one "
                f"of {self.max_region_size} pairs"
            )
        self.scale_reward = bool(scale_reward)
        self.min_widths = self.space.width * self.min_dims_range_ratio
        self.regions: list[Region] = [self._new_region(self.space.low, self.space.high, None)]
        self.splits = 0
        """Successful splits (the curriculum's version)."""
        self.sampled = False
        """Whether a task was proposed yet (the reference's first mutation is random)."""

    def _new_region(self, low: np.ndarray, high: np.ndarray, parent: int | None) -> Region:
        return Region(
            np.array(low, dtype=np.float64),
            np.array(high, dtype=np.float64),
            parent,
            self.max_region_size + 1,
        )

    # -- learning progress ----------------------------------------------------------

    def region_alp(self, rewards: Sequence[float]) -> float:
        """The reference's ``compute_alp``: |mean(older half) - mean(newer half)| of the
        last ``alp_window_size`` returns (0 for 2 returns or fewer)."""
        n = len(rewards)
        if n <= 2:
            return 0.0
        window = min(n, self.alp_window)
        half = window // 2
        recent = list(islice(rewards, n - window, n))
        older, newer = recent[: window - half], recent[window - half :]
        return abs(math.fsum(older) / len(older) - math.fsum(newer) / len(newer))

    # -- updates ----------------------------------------------------------------------

    def curriculum_version(self) -> int:
        return self.splits

    def _update(self, task: np.ndarray, raw_reward: float, reward: float) -> None:
        value = reward if self.scale_reward else raw_reward
        touched: list[int] = []
        to_split: list[int] = []
        self._add(0, task, task.tolist(), value, touched, to_split)
        # The reference asserts a single leaf needs a split; two can when a task lies
        # exactly on a cut (it is in both halves): each is split in turn.
        for index in to_split:
            self._split(index)
        for index in touched:
            region = self.regions[index]
            region.alp = self.region_alp(region.rewards)

    def _add(
        self,
        index: int,
        task: np.ndarray,
        values: list[float],
        value: float,
        touched: list[int],
        to_split: list[int],
    ) -> None:
        """The reference's ``add_task_reward``: into every region holding the task,
        children first; a leaf that overflows is marked for splitting."""
        region = self.regions[index]
        if not region.contains(values):
            return
        touched.append(index)
        for child in region.children:
            self._add(child, task, values, value, touched, to_split)
        region.tasks.append(task.copy())
        region.rewards.append(value)
        if not region.children and len(region.rewards) > self.max_region_size:
            to_split.append(index)

    def _split(self, index: int) -> None:
        region = self.regions[index]
        rewards = np.array(region.rewards, dtype=np.float64)
        tasks = np.array(region.tasks, dtype=np.float64).reshape(-1, self.space.dim)
        best_score, best = 0.0, None
        alps = (0.0, 0.0)
        for _ in range(self.nb_split_attempts):
            cut = self._draw_cut(region, tasks)
            if cut is None:
                continue
            first, low2, high1, valid = cut
            alps = (self.region_alp(rewards[first]), self.region_alp(rewards[~first]))
            # len(sub_reg1) * len(sub_reg2) in the reference: both are 2 (the pair of
            # deques), so the score is 4 |ALP1 - ALP2|.
            score = 4 * abs(alps[0] - alps[1])
            if score >= best_score and valid:
                best_score, best = score, (first, low2, high1)
        if best is None:
            kept_rewards = list(region.rewards)[self.discarded : self.max_region_size + 1]
            kept_tasks = list(region.tasks)[self.discarded : self.max_region_size + 1]
            region.capacity = None
            region.rewards = deque(kept_rewards)
            region.tasks = deque(kept_tasks)
            return
        first, low2, high1 = best
        halves = ((region.low, high1, first), (low2, region.high, ~first))
        for (low, high, members), alp in zip(halves, alps, strict=True):
            child = self._new_region(low, high, index)
            child.rewards.extend(rewards[members].tolist())
            child.tasks.extend(task for task in tasks[members])
            child.alp = alp  # the last cut's, as the reference
            region.children.append(len(self.regions))
            self.regions.append(child)
        self.splits += 1

    def _draw_cut(
        self, region: Region, tasks: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool] | None:
        """A random cut leaving ``min_region_size`` pairs on both sides: the mask of the
        first half's pairs, the second half's low corner, the first half's high corner
        and whether both halves are wide enough; None after :data:`MAX_CUT_DRAWS`."""
        n = tasks.shape[0]
        for _ in range(MAX_CUT_DRAWS):
            dim = int(self._rng.integers(self.space.dim))
            threshold = region.low[dim] + self._rng.random() * (region.high[dim] - region.low[dim])
            high1 = region.high.copy()
            high1[dim] = threshold
            low2 = region.low.copy()
            low2[dim] = threshold
            valid = bool(
                np.all(high1 - region.low >= self.min_widths)
                and np.all(region.high - low2 >= self.min_widths)
            )
            first = np.all((tasks >= region.low) & (tasks <= high1), axis=1)
            inside = int(first.sum())
            if inside >= self.min_region_size and n - inside >= self.min_region_size:
                return first, low2, high1, valid
        return None

    # -- sampling ---------------------------------------------------------------------

    def _pick_region(self) -> int:
        alps = np.array([region.alp for region in self.regions])
        total = float(alps.sum())
        if total == 0:
            return int(self._rng.integers(alps.size))
        cdf = np.cumsum(alps / total)
        return min(int(np.searchsorted(cdf, self._rng.random(), side="right")), alps.size - 1)

    def _uniform_in(self, region: Region) -> np.ndarray:
        return region.low + self._rng.random(self.space.dim) * (region.high - region.low)

    def _sample(self) -> np.ndarray:
        mode = self._rng.random()
        if mode < MUTATION_MODE and self.sampled:
            task = self._mutated_worst()
        elif mode < RANDOM_TASK_MODE:
            task = self.space.uniform(self._rng)
        else:
            task = self._uniform_in(self.regions[self._pick_region()])
        self.sampled = True
        return task

    def _mutated_worst(self) -> np.ndarray:
        region = self.regions[self._pick_region()]
        if not region.rewards:  # only before the first report (the reference fails)
            return self.space.uniform(self._rng)
        worst = region.tasks[int(np.argmin(np.array(region.rewards)))]
        task = worst + MUTATION_STD * self._rng.standard_normal(self.space.dim)
        clipped = np.clip(task, region.low + MUTATION_MARGIN, region.high - MUTATION_MARGIN)
        return self.space.clip(clipped)

    # -- introspection and state ------------------------------------------------------

    def curriculum_state(self) -> CurriculumState:
        alps = [region.alp for region in self.regions]
        leaves = sum(1 for region in self.regions if not region.children)
        return CurriculumState(
            self.name,
            self.episodes,
            fit_count=0,
            random_ratio=RANDOM_TASK_MODE - MUTATION_MODE,
            in_index=self.splits,
            extra={
                "regions": float(len(self.regions)),
                "leaves": float(leaves),
                "max_region_alp": float(max(alps)),
            },
        )

    def hyperparameters(self) -> dict[str, Any]:
        return {
            "max_region_size": self.max_region_size,
            "alp_window_size": self.alp_window_setting,
            "nb_split_attempts": self.nb_split_attempts,
            "min_region_size": self.min_region_setting,
            "min_dims_range_ratio": self.min_dims_range_ratio,
            "discard_ratio": self.discard_ratio,
            "scale_reward": self.scale_reward,
        }

    def _state(self) -> dict[str, Any]:
        return {
            "regions": [region.to_state() for region in self.regions],
            "splits": self.splits,
            "sampled": self.sampled,
        }

    def _restore(self, state: dict[str, Any]) -> None:
        dim = self.space.dim
        regions: list[Region] = []
        for i, stored in enumerate(state["regions"]):
            low = np.asarray(stored["low"], dtype=np.float64).reshape(-1)
            high = np.asarray(stored["high"], dtype=np.float64).reshape(-1)
            parent = int(stored["parent"])
            capacity = int(stored["capacity"])
            rewards = np.asarray(stored["rewards"], dtype=np.float64).reshape(-1)
            tasks = np.array(stored["tasks"], dtype=np.float64).reshape(-1, dim)
            if low.size != dim or high.size != dim or np.any(low > high):
                raise ValueError(f"RIAC region {i} has bad bounds")
            if (i == 0) != (parent == -1) or parent >= i:
                raise ValueError(f"RIAC region {i} has parent {parent}: not a tree in order")
            if capacity not in (-1, self.max_region_size + 1):
                raise ValueError(f"RIAC region {i} has capacity {capacity}")
            if rewards.size != tasks.shape[0]:
                raise ValueError(
                    f"RIAC region {i} holds {rewards.size} returns and {tasks.shape[0]} tasks"
                )
            if capacity != -1 and rewards.size > capacity:
                raise ValueError(f"RIAC region {i} holds more than its capacity")
            region = Region(
                low,
                high,
                None if parent == -1 else parent,
                None if capacity == -1 else capacity,
                deque(rewards.tolist()),
                deque(list(tasks)),
                float(stored["alp"]),
            )
            regions.append(region)
            if parent >= 0:
                regions[parent].children.append(i)
        if not regions or any(len(r.children) not in (0, 2) for r in regions):
            raise ValueError("RIAC regions must form a binary tree")
        splits = int(state["splits"])
        if splits != (len(regions) - 1) // 2:
            raise ValueError(f"RIAC split count {splits} does not match {len(regions)} regions")
        self.regions = regions
        self.splits = splits
        self.sampled = bool(state["sampled"])
