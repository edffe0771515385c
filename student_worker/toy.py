"""The cheap toy student: a grid of competences (the reference, "The cheap toy student").

The task box is cut into ``cells_per_dim`` cells per dimension. Each cell holds a
competence in 0..100. Practising a task in a cell raises that cell's competence by 1 if it
is the origin cell, or if one of its "previous" neighbours (every index equal or one less,
diagonals included, not the cell itself) is already mastered (competence >= 75): skills
spread outward from the origin, so a teacher must find the frontier to make progress.
The return of an episode is the cell's competence / 100 after the update (plus optional
Gaussian noise). The score is the % of cells with competence above 75.

``grid_transform`` changes which task-space cell plays which grid role, per seed, so a
prior learned on one student does not fit another exactly:

- ``"none"``: cell (0, ..., 0) at the box's low corner is the origin;
- ``"flip"``: a random symmetry of the grid (axis permutation plus per-axis reflection),
  i.e. a rotation/reflection of the whole grid: the geometry stays continuous;
- ``"shuffle"``: a random permutation of the cell rows along every axis: neighbours in
  the grid are scattered across the task space.

``rotation`` (0..3, with ``grid_transform="none"``) turns the grid by that many quarter
turns counter-clockwise in the first two task dimensions, the same for every seed: the
hidden "morphology" of the Meta-ACL classroom toy (flowersteam/meta-acl
``teachDRL/toy_env/classroom_toy_env.py``, ``ClassroomToyEnv(nb_task_space_rot=k)``,
which rotates the task about the box centre before finding its cell). Kind k's origin
cell is then at the corner (0, 0), (0, 1), (1, 1) or (1, 0) of the unit box.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["GRID_TRANSFORMS", "ToyStudent", "ToyStudentConfig"]

GRID_TRANSFORMS = ("none", "flip", "shuffle")


@dataclass(frozen=True)
class ToyStudentConfig:
    """Shape and rules of the grid student."""

    cells_per_dim: int = 10
    """Cells along every task dimension (10 x 10 in the reference)."""
    max_competence: int = 100
    """Competence of a fully learnt cell; returns are competence / max_competence."""
    mastery_threshold: int = 75
    """Competence at which a cell unlocks its successors; score counts cells above it."""
    reward_noise: float = 0.0
    """Standard deviation of Gaussian noise added to every return."""
    grid_transform: str = "none"
    """``"none"``, ``"flip"`` or ``"shuffle"`` (see the module docstring)."""
    rotation: int = 0
    """Quarter turns of the grid (0..3; the classroom toy's student kind)."""

    def __post_init__(self) -> None:
        if self.cells_per_dim < 2:
            raise ValueError(f"cells_per_dim must be >= 2, got {self.cells_per_dim}")
        if not 0 < self.mastery_threshold <= self.max_competence:
            raise ValueError(
                f"need 0 < mastery_threshold <= max_competence, got "
                f"{self.mastery_threshold}, {self.max_competence}"
            )
        if not self.reward_noise >= 0:
            raise ValueError(f"reward_noise must be >= 0, got {self.reward_noise}")
        if self.grid_transform not in GRID_TRANSFORMS:
            raise ValueError(
                f"grid_transform must be one of {GRID_TRANSFORMS}, got {self.grid_transform!r}"
            )
        if isinstance(self.rotation, bool) or self.rotation not in (0, 1, 2, 3):
            raise ValueError(f"rotation must be 0, 1, 2 or 3 quarter turns, got {self.rotation!r}")
        if self.rotation and self.grid_transform != "none":
            raise ValueError(
                f"rotation applies to the plain grid only (grid_transform='none'), "
                f"got grid_transform={self.grid_transform!r}"
            )


class ToyStudent:
    """A grid student over the box ``[low, high]``; deterministic given its seed."""

    def __init__(
        self,
        low: Sequence[float],
        high: Sequence[float],
        seed: int,
        config: ToyStudentConfig | None = None,
    ) -> None:
        self.config = config or ToyStudentConfig()
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape or np.any(self.low >= self.high):
            raise ValueError(f"toy student needs low < high, got low={low} high={high}")
        self.dim = int(self.low.size)
        self.seed = int(seed)
        layout_seed, noise_seed = np.random.SeedSequence(self.seed).spawn(2)
        self._axis_maps = _grid_layout(
            self.dim,
            self.config.cells_per_dim,
            self.config.grid_transform,
            layout_seed,
            self.config.rotation,
        )
        self._noise_rng = np.random.default_rng(noise_seed)
        self.competence = np.zeros((self.config.cells_per_dim,) * self.dim, dtype=np.int64)
        # Offsets to the "previous" neighbours: each index equal or one less, not all equal.
        self._previous = [o for o in itertools.product((0, -1), repeat=self.dim) if any(o)]
        # The same arithmetic on Python floats, for cell_of: a numpy call on two numbers
        # costs more than the whole episode.
        self._low_list: list[float] = self.low.tolist()
        self._width_list: list[float] = (self.high - self.low).tolist()
        source_axes, axis_maps = self._axis_maps
        self._grid_axes = [(source_axes[d], axis_maps[d].tolist()) for d in range(self.dim)]
        self._neighbours: dict[tuple[int, ...], list[tuple[int, ...]]] = {}

    def cell_of(self, task: Sequence[float] | np.ndarray) -> tuple[int, ...]:
        """Grid coordinates (after the transform) of the cell holding ``task``."""
        values: list[float] | None = None
        if isinstance(task, np.ndarray):
            values = task.tolist() if task.ndim == 1 else None
        else:
            try:
                values = [float(x) for x in task]
            except (TypeError, ValueError):
                values = None
        n = self.config.cells_per_dim
        if values is not None and len(values) == self.dim:
            raw = []
            for value, low, width in zip(values, self._low_list, self._width_list, strict=True):
                # Bit for bit what numpy computes: (task - low) / (high - low) * n, floored.
                scaled = (float(value) - low) / width * n
                if not math.isfinite(scaled):
                    return self._cell_of_array(task)
                index = math.floor(scaled)
                raw.append(0 if index < 0 else n - 1 if index >= n else index)
            return tuple(grid[raw[source]] for source, grid in self._grid_axes)
        return self._cell_of_array(task)

    def _cell_of_array(self, task: Sequence[float] | np.ndarray) -> tuple[int, ...]:
        unit = (np.asarray(task, dtype=np.float64) - self.low) / (self.high - self.low)
        n = self.config.cells_per_dim
        raw = np.clip(np.floor(unit * n).astype(np.int64), 0, n - 1)
        return self._to_grid(raw)

    def _to_grid(self, raw: np.ndarray) -> tuple[int, ...]:
        source_axes, axis_maps = self._axis_maps
        return tuple(int(axis_maps[d][raw[source_axes[d]]]) for d in range(self.dim))

    def episode(self, task: Sequence[float] | np.ndarray) -> float:
        """Practise ``task`` once; return the episode's return."""
        cell = self.cell_of(task)
        competence = int(self.competence[cell])
        if self._can_learn(cell):
            competence = min(competence + 1, self.config.max_competence)
            self.competence[cell] = competence
        reward = float(competence) / self.config.max_competence
        if self.config.reward_noise > 0:
            reward += float(self._noise_rng.normal(0.0, self.config.reward_noise))
        return reward

    def _can_learn(self, cell: tuple[int, ...]) -> bool:
        if not any(cell):
            return True
        neighbours = self._neighbours.get(cell)
        if neighbours is None:
            neighbours = []
            for offset in self._previous:
                neighbour = tuple(c + o for c, o in zip(cell, offset, strict=True))
                if min(neighbour) >= 0:
                    neighbours.append(neighbour)
            self._neighbours[cell] = neighbours
        threshold = self.config.mastery_threshold
        competence = self.competence
        return any(competence[neighbour] >= threshold for neighbour in neighbours)

    def profile(self, tasks: Sequence[Sequence[float]] | np.ndarray) -> list[float]:
        """Returns on ``tasks`` without practising them: each task's cell competence /
        max_competence, noise-free (the reference's pre-test vector is the competence
        grid, Meta-ACL's knowledge-component profile)."""
        top = self.config.max_competence
        return [float(self.competence[self.cell_of(task)]) / top for task in tasks]

    def score(self) -> float:
        """% of cells mastered (competence above the mastery threshold)."""
        mastered = self.competence > self.config.mastery_threshold
        return 100.0 * float(mastered.mean())

    def origin_task(self) -> np.ndarray:
        """Centre of the origin cell, in task coordinates (where learning can start)."""
        return self._cell_centre((0,) * self.dim)

    def oracle_corners(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit-box centres of the origin cell and of the last cell to be learnt.

        These are the Oracle's easy and hard corners for this student's layout.
        """
        last = (self.config.cells_per_dim - 1,) * self.dim
        unit = [
            (self._cell_centre(cell) - self.low) / (self.high - self.low)
            for cell in ((0,) * self.dim, last)
        ]
        return unit[0], unit[1]

    def _cell_centre(self, grid_cell: tuple[int, ...]) -> np.ndarray:
        source_axes, axis_maps = self._axis_maps
        raw = np.empty(self.dim, dtype=np.int64)
        for d in range(self.dim):
            raw[source_axes[d]] = int(np.flatnonzero(axis_maps[d] == grid_cell[d])[0])
        unit = (raw + 0.5) / self.config.cells_per_dim
        return self.low + unit * (self.high - self.low)

    def state_dict(self) -> dict[str, Any]:
        """Competences and the noise RNG: a fine-tuned second run starts from these."""
        return {
            "competence": self.competence.copy(),
            "noise_rng": self._noise_rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        competence = np.asarray(state["competence"], dtype=np.int64)
        if competence.shape != self.competence.shape:
            raise ValueError(
                f"competence grid has shape {competence.shape}, expected {self.competence.shape}"
            )
        rng = np.random.default_rng()
        rng.bit_generator.state = state["noise_rng"]
        self.competence = competence.copy()
        self._noise_rng = rng


def _grid_layout(
    dim: int, cells: int, transform: str, seed: np.random.SeedSequence, rotation: int = 0
) -> tuple[list[int], list[np.ndarray]]:
    """For grid axis d: which task axis feeds it, and a map task-cell -> grid-cell."""
    rng = np.random.default_rng(seed)
    identity = np.arange(cells)
    if transform == "none" and rotation:
        if dim < 2:
            raise ValueError(f"rotation needs at least 2 task dimensions, got {dim}")
        # A quarter turn counter-clockwise maps task cell (x, y) to grid cell (n-1-y, x).
        axes, maps = list(range(dim)), [identity] * dim
        for _ in range(rotation):
            axes[0], axes[1] = axes[1], axes[0]
            maps[0], maps[1] = cells - 1 - maps[1], maps[0]
        return axes, maps
    if transform == "none":
        return list(range(dim)), [identity] * dim
    if transform == "flip":
        axes = [int(a) for a in rng.permutation(dim)]
        maps = [identity[::-1].copy() if rng.random() < 0.5 else identity for _ in range(dim)]
        return axes, maps
    return list(range(dim)), [rng.permutation(cells) for _ in range(dim)]
