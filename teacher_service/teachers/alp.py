"""Absolute learning progress against the whole history (AGAIN appendix A, Eq. 2).

``alp_new = |r_new - r_old|`` where ``r_old`` is the (normalised) return of the nearest
previously seen task, exact Euclidean 1-NN over every (task, return) pair so far. The
history grows to tens of thousands of episodes per student.

The reference search, *the* definition of the neighbour chosen, ties included, is a
KD-tree over most of the history plus a brute-force scan of the few points added since
the tree was last rebuilt (the tree's pick among equidistant points, then the tail only
if strictly nearer). The tree is rebuilt when that unindexed tail exceeds ``O(sqrt(n))``
points; it is built from those points, with fixed build options, when a search first
needs it.

Two faster searches answer first, and only when their nearest point is *clear*: nearer
than every other point by a relative margin (:data:`_CLEAR_MARGIN`) far above round-off,
so every exact search, the reference included, picks it. When it is not (exact
duplicates, e.g. tasks clipped onto a corner of the box, equidistant ties, near-ties, or
a neighbour out of reach) the reference search decides, so the neighbour, and ALP, stay
bit for bit those of the reference.

* Up to :data:`BRUTE_FORCE_MAX` points: one vectorised numpy scan of every point.
* Longer histories of up to :data:`GRID_MAX_DIM` dimensions: a uniform grid of cubic
  cells (:class:`_Grid`), built from the whole history when it first outgrows
  ``BRUTE_FORCE_MAX`` and then filled point by point (no tail). Its origin is the
  points' lower corner; its cell size gives about two distinct points in an average
  point's cell (from the bounding box, halved while clusters crowd the cells), and it is
  re-sized once that reaches six. Later points outside the first points' box go to the
  nearest boundary cell (coordinates clamped), which keeps the stop rule exact. A search
  visits rings of cells of growing Chebyshev radius around the query's (clamped) cell
  and stops once the nearest point found is nearer than any unvisited cell can be (a
  face of the searched cube, with a small absolute slack for round-off); past a budget
  of cells (:data:`_GRID_CELL_BUDGET`) it leaves the query to the reference. The search
  is plain Python over dicts and ``math.dist``: a few microseconds where one
  ``cKDTree.query`` costs tens (benchmarks/service_load/alp-grid-search.txt).
* More dimensions: the reference search itself (a cell's neighbourhood grows as 3**dim).

Nothing of the grid is stored: :meth:`ALPHistory.to_state` keeps ``tasks``, ``rewards``,
``alps`` and ``indexed`` as before, and a restored history builds its own grid. See
docs/teachers-in-detail.md.
"""

from __future__ import annotations

import itertools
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

GRID_MAX_DIM = 3
"""Histories of tasks of up to this many dimensions are searched with the exact grid past
:data:`BRUTE_FORCE_MAX` points; in more dimensions every search queries the KD-tree. A
cell's neighbourhood grows as ``3**dim`` cells: measured at 10k uniform points the grid
is about 6x faster than one ``cKDTree.query`` call in 1-D, 3.5x in 2-D, 1.8x in 3-D, even
in 4-D and 2x slower in 5-D (benchmarks/service_load/alp-grid-search.txt)."""

_GRID_POINTS_PER_CELL = 2.0
"""Cell size target: the number of distinct points in the cell of an average point."""

_GRID_REBUILD_OCCUPANCY = 6.0
"""The grid is re-sized once the cell of an average point holds this many distinct points."""

_GRID_MAX_HALVINGS = 12
_GRID_CELL_BUDGET = 125
"""Rings are searched while the cube they span holds at most this many cells (at least
the first ring); a query the rings do not settle by then goes to the KD-tree."""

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
        self._grid: _Grid | None = None
        """The grid over the whole history (up to GRID_MAX_DIM dimensions), built when the
        history first outgrows BRUTE_FORCE_MAX, then filled as episodes are added."""
        self._grid_off = False  # a non-finite task was recorded: the tree search only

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
        if self._grid is not None:
            point = tuple(self._tasks[self._size - 1].tolist())
            if not math.isfinite(sum(point)):
                self._grid, self._grid_off = None, True  # the tree search copes, as before
            else:
                self._grid.insert(point, self._size - 1)
                if self._grid.crowded():
                    self._grid = _Grid(self._tasks[: self._size])
        if self._size - self._indexed > max(_MIN_TAIL, 4 * math.isqrt(self._size)):
            self._rebuild(self._size)

    def _nearest(self, task: np.ndarray) -> int:
        if self._size <= BRUTE_FORCE_MAX:
            # Squared distances as column sums of squared offsets: a third cheaper than
            # einsum's dispatch on a few hundred points. Any exact-to-round-off sum will do:
            # only a clear nearest (by a margin far above round-off) is taken from it.
            offsets = self._tasks[: self._size] - task
            offsets *= offsets
            squared = offsets[:, 0]
            for column in range(1, self.dim):
                squared = squared + offsets[:, column]
            j = int(squared.argmin())
            clear = np.count_nonzero(squared <= squared[j] * (1.0 + _CLEAR_MARGIN)) == 1
            if clear:
                return j
        elif self.dim <= GRID_MAX_DIM and not self._grid_off:
            if self._grid is None:
                if not np.isfinite(self._tasks[: self._size]).all():
                    self._grid_off = True
                    return self._nearest_by_tree(task)
                self._grid = _Grid(self._tasks[: self._size])
            query = task.tolist() if isinstance(task, np.ndarray) and task.ndim == 1 else None
            j = self._grid.nearest(query if query is not None else _as_list(task, self.dim))
            if j >= 0:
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
        # Past BRUTE_FORCE_MAX every search queries the tree unless the grid answers;
        # where that is the rule, or below, the tree is built when one first needs it.
        eager = upto > BRUTE_FORCE_MAX and self.dim > GRID_MAX_DIM
        self._tree = _kd_tree(self._tasks[:upto]) if eager else None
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


def _as_list(task: Any, dim: int) -> list[float]:
    return np.asarray(task, dtype=np.float64).reshape(dim).tolist()


def _kd_tree(points: np.ndarray) -> cKDTree:
    # These build options fix the tree's shape, and with it its pick among equidistant
    # points: they must stay as the histories stored so far were searched with.
    return cKDTree(points.copy(), balanced_tree=False, compact_nodes=False)


class _Grid:
    """Exact 1-NN over a uniform grid of cubic cells, filled incrementally.

    Each cell (a dict keyed by a linear cell number) maps the distinct coordinates that
    fall in it to their history index, or to -1 for coordinates seen more than once
    (an exact duplicate is never a clear neighbour). The origin and cell size come from
    the points when the grid is (re)built; points outside that range, later, go to the
    nearest boundary cell (coordinates clamped). That keeps the stop rule exact: a point
    in cell ``k >= 1`` of a dimension lies at or above that cell's lower face, and one in
    cell ``k <= m - 2`` below its upper face, clamped or not.
    """

    def __init__(self, points: np.ndarray) -> None:
        dim = points.shape[1]
        self.dim = dim
        distinct = np.unique(points, axis=0)
        lo, hi = points.min(axis=0), points.max(axis=0)
        self.h = h = _cell_size(distinct, lo, hi)
        self.lo = lo.tolist()
        self.inv_h = 1.0 / h
        self.m = np.maximum(1, np.ceil((hi - lo) / h)).astype(np.int64).tolist()
        per_side = [1 + 2 * r for r in range(64)]
        self.max_ring = max(
            1, max(r for r in range(len(per_side)) if per_side[r] ** dim <= _GRID_CELL_BUDGET)
        )
        pad = self.max_ring
        self.strides = []
        stride = 1
        for i in range(dim):  # padding keeps every searched cell's number unique
            self.strides.append(stride)
            stride *= self.m[i] + 2 * pad
        self.shells = []
        for r in range(self.max_ring + 1):
            shell = [
                sum(o * s for o, s in zip(offset, self.strides, strict=True))
                for offset in itertools.product(range(-r, r + 1), repeat=dim)
                if max(map(abs, offset), default=0) == r
            ]
            self.shells.append(shell)
        self.scale = float(np.abs(lo).max() + np.abs(hi).max() + (pad + 2) * h)
        self.cells: dict[int, dict[tuple[float, ...], int]] = {}
        self.distinct = 0
        self.square_sum = 0  # sum over cells of (distinct points in it) ** 2
        for index, point in enumerate(points.tolist()):
            self.insert(tuple(point), index)
        # Crowded: twice as crowded as built (at least _GRID_REBUILD_OCCUPANCY), so that a
        # grid that its halvings could not thin out is not rebuilt at every insert.
        self.rebuild_above = max(
            _GRID_REBUILD_OCCUPANCY, 2.0 * self.square_sum / max(1, self.distinct)
        )

    def insert(self, point: tuple[float, ...], index: int) -> None:
        key, inv_h, pad = 0, self.inv_h, self.max_ring  # the point's cell number
        for x, lo, m, stride in zip(point, self.lo, self.m, self.strides, strict=True):
            f = (x - lo) * inv_h
            key += ((int(f) if 0.0 <= f < m else m - 1 if f >= m else 0) + pad) * stride
        cell = self.cells.get(key)
        if cell is None:
            self.cells[key] = {point: index}
        elif point in cell:
            cell[point] = -1
            return
        else:
            cell[point] = index
        self.square_sum += 2 * len(self.cells[key]) - 1
        self.distinct += 1

    def crowded(self) -> bool:
        return self.square_sum > self.rebuild_above * self.distinct

    def nearest(self, query: list[float]) -> int:
        """The index of the clear nearest point, or -1 where there is none (ties, near-ties,
        or a neighbour the rings did not reach): then the reference search decides."""
        h, inv_h, pad = self.h, self.inv_h, self.max_ring
        cell, below, centre = [], [], 0
        for x, low, m, stride in zip(query, self.lo, self.m, self.strides, strict=True):
            f = (x - low) * inv_h
            c = int(f) if 0.0 <= f < m else m - 1 if f >= m else 0  # NaN: 0, then no match
            cell.append(c)
            below.append(x - (low + c * h))
            centre += (c + pad) * stride
        m = self.m
        slack = 1e-12 * (self.scale + max(map(abs, query)))
        best, second, best_index = math.inf, math.inf, -1
        dist, cells = math.dist, self.cells
        for ring, shell in enumerate(self.shells):
            for offset in shell:
                points = cells.get(centre + offset)
                if points is None:
                    continue
                for point, index in points.items():
                    d = dist(point, query)
                    if d < second:
                        if d < best:
                            second, best, best_index = best, d, index
                        else:
                            second = d
            if ring == 0:  # the own cell's faces are too near to settle a search
                continue
            # The nearest unvisited cell: across a face of the cube of this ring.
            bound = math.inf
            for i in range(self.dim):
                if cell[i] - ring >= 1:
                    bound = min(bound, below[i] + ring * h)
                if cell[i] + ring + 1 <= m[i] - 1:
                    bound = min(bound, (ring + 1) * h - below[i])
            bound -= slack
            best_sq = best * best
            if bound > 0 and bound * bound > best_sq * (1.0 + 2 * _CLEAR_MARGIN):
                if best_index >= 0 and second * second > best_sq * (1.0 + _CLEAR_MARGIN):
                    return best_index
                return -1
        return -1


def _cell_size(distinct: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """A cube side giving about _GRID_POINTS_PER_CELL distinct points in an average
    point's cell: first from the bounding box, then halved while clusters crowd it."""
    extent = hi - lo
    wide = extent > 0
    if not wide.any():
        return 1.0
    target = max(1.0, len(distinct) / _GRID_POINTS_PER_CELL)
    h = 1.0
    while True:  # dimensions narrower than one cell get one cell and no say in its size
        h = float(np.prod(extent[wide]) / target) ** (1.0 / int(wide.sum()))
        narrower = wide & (extent > h)
        if narrower.sum() == wide.sum() or not narrower.any():
            break
        wide = narrower
    for _ in range(_GRID_MAX_HALVINGS):
        cells = np.minimum(
            ((distinct - lo) / h).astype(np.int64), np.ceil(extent / h).astype(np.int64)
        )
        _, counts = np.unique(cells, axis=0, return_counts=True)
        if float(np.square(counts, dtype=np.float64).sum()) <= 2 * _GRID_POINTS_PER_CELL * len(
            distinct
        ):
            break
        h /= 2
    return h
