"""Absolute learning progress against the whole history (AGAIN appendix A, Eq. 2).

``alp_new = |r_new - r_old|`` where ``r_old`` is the (normalised) return of the nearest
previously seen task, exact Euclidean 1-NN over every (task, return) pair so far. The
history grows to tens of thousands of episodes per student, so the nearest neighbour is
found with a KD-tree over most of the history plus a brute-force scan of the few points
added since the tree was last rebuilt. The tree is rebuilt when that unindexed tail
exceeds ``O(sqrt(n))`` points, which keeps both the scan and the amortised rebuild cost
sub-linear per episode.

That tree-plus-tail search is *the* definition of the neighbour chosen, ties included
(the tree's pick among equidistant points, then the tail only if strictly nearer). A
short history (up to :data:`BRUTE_FORCE_MAX` points) is searched faster by one
vectorised scan of every point, which returns the same neighbour whenever it is clear:
nearer than every other point by a relative margin far above round-off. When it is not
(exact duplicates, e.g. tasks clipped onto a corner of the box, or a near-tie), the
tree-plus-tail search decides, as before; the tree is built on demand from the same
points, so it is the tree the rebuild schedule implies. See docs/teachers-in-detail.md.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["ALP_WARMUP", "BRUTE_FORCE_MAX", "ALPHistory"]

ALP_WARMUP = 5
"""While the history holds this many entries or fewer, the ALP of a new episode is 0."""

BRUTE_FORCE_MAX = 1024
"""Histories up to this size are scanned whole (numpy) instead of querying the KD-tree:
below about a thousand 2-D points one scan costs less than one ``cKDTree.query`` call."""

_CLEAR_MARGIN = 1e-9
"""A nearest point is *clear* when every other point is farther by this relative margin
in squared distance: far above the ~1e-16 round-off of any way of computing it, so every
exact search (the KD-tree's included) picks it."""

_MIN_TAIL = 64
_INITIAL_CAPACITY = 1024


class ALPHistory:
    """Growing history of (task, normalised return, alp) with fast 1-NN look-ups."""

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self._tasks = np.empty((_INITIAL_CAPACITY, dim))
        self._rewards = np.empty(_INITIAL_CAPACITY)
        self._alps = np.empty(_INITIAL_CAPACITY)
        self._size = 0
        self._indexed = 0  # history[:_indexed] is in the tree, the tail is scanned
        self._tree: cKDTree | None = None
        """The KD-tree over ``history[:_indexed]``, built on first need after a rebuild."""

    def __len__(self) -> int:
        return self._size

    @property
    def tasks(self) -> np.ndarray:
        return self._tasks[: self._size]

    @property
    def rewards(self) -> np.ndarray:
        """Normalised returns, in the order the episodes were reported."""
        return self._rewards[: self._size]

    @property
    def alps(self) -> np.ndarray:
        return self._alps[: self._size]

    def alp(self, task: np.ndarray, reward: float) -> float:
        """ALP of a new episode, without recording it."""
        if self._size <= ALP_WARMUP:
            return 0.0
        return abs(reward - float(self._rewards[self._nearest(task)]))

    def add(self, task: np.ndarray, reward: float, alp: float) -> None:
        if self._size == self._tasks.shape[0]:
            self._grow()
        self._tasks[self._size] = task
        self._rewards[self._size] = reward
        self._alps[self._size] = alp
        self._size += 1
        if self._size - self._indexed > max(_MIN_TAIL, 4 * math.isqrt(self._size)):
            self._rebuild(self._size)

    def _nearest(self, task: np.ndarray) -> int:
        if self._size <= BRUTE_FORCE_MAX:
            offsets = self._tasks[: self._size] - task
            squared = np.einsum("ij,ij->i", offsets, offsets)
            j = int(squared.argmin())
            clear = np.count_nonzero(squared <= squared[j] * (1.0 + _CLEAR_MARGIN)) == 1
            if clear:
                return j
        return self._nearest_by_tree(task)

    def _nearest_by_tree(self, task: np.ndarray) -> int:
        """The reference search: the KD-tree's nearest, or the tail's if strictly nearer."""
        best_index, best_sq = -1, math.inf
        if self._indexed > 0:
            if self._tree is None:
                self._tree = _kd_tree(self._tasks[: self._indexed])
            distance, index = self._tree.query(task)
            best_index, best_sq = int(index), float(distance) ** 2
        if self._indexed < self._size:
            tail = self._tasks[self._indexed : self._size] - task
            squared = np.einsum("ij,ij->i", tail, tail)
            j = int(np.argmin(squared))
            # Strict: on a tie the older (indexed) point wins, identically after restore.
            if squared[j] < best_sq:
                best_index = self._indexed + j
        return best_index

    def _rebuild(self, upto: int) -> None:
        # Past BRUTE_FORCE_MAX every search queries the tree; below, few ever do, so the
        # tree is built when one first needs it.
        self._tree = _kd_tree(self._tasks[:upto]) if upto > BRUTE_FORCE_MAX else None
        self._indexed = upto

    def _grow(self) -> None:
        capacity = 2 * self._tasks.shape[0]
        for name in ("_tasks", "_rewards", "_alps"):
            old = getattr(self, name)
            new = np.empty((capacity, *old.shape[1:]))
            new[: self._size] = old[: self._size]
            setattr(self, name, new)

    def to_state(self) -> dict[str, Any]:
        return {
            "tasks": self.tasks.copy(),
            "rewards": self.rewards.copy(),
            "alps": self.alps.copy(),
            "indexed": self._indexed,
        }

    @classmethod
    def from_state(cls, dim: int, state: dict[str, Any]) -> ALPHistory:
        tasks = np.asarray(state["tasks"], dtype=np.float64).reshape(-1, dim)
        rewards = np.asarray(state["rewards"], dtype=np.float64).reshape(-1)
        alps = np.asarray(state["alps"], dtype=np.float64).reshape(-1)
        indexed = int(state["indexed"])
        if not (tasks.shape[0] == rewards.size == alps.size) or not 0 <= indexed <= rewards.size:
            raise ValueError("inconsistent ALP history in state: array lengths do not match")
        history = cls(dim)
        capacity = max(_INITIAL_CAPACITY, 1 << max(0, (rewards.size - 1).bit_length()))
        history._tasks = np.empty((capacity, dim))
        history._rewards = np.empty(capacity)
        history._alps = np.empty(capacity)
        history._tasks[: rewards.size] = tasks
        history._rewards[: rewards.size] = rewards
        history._alps[: rewards.size] = alps
        history._size = rewards.size
        # The same tree/tail split as before the save gives the same tie-breaking.
        if indexed > 0:
            history._rebuild(indexed)
        return history


def _kd_tree(points: np.ndarray) -> cKDTree:
    # These build options fix the tree's shape, and with it its pick among equidistant
    # points: they must stay as the histories stored so far were searched with.
    return cKDTree(points.copy(), balanced_tree=False, compact_nodes=False)
