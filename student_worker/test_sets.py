"""Fixed Stump Tracks test sets and the deterministic evaluation that scores a student.

the reference, "Stump Tracks": a task is mastered when the deterministic policy's return
exceeds 230; performance is the % of a fixed test set mastered, one episode per task.

* ``uniform-50`` (default): 50 tasks drawn uniformly in the task box with a fixed seed, as
  in Portelas et al. (2019).
* ``grid-100``: the 100 centres of a 10 x 10 grid of equal cells over the box (stump height
  0.15, 0.45, ..., 2.85; spacing 0.3, 0.9, ..., 5.7), as in the later benchmark. Centres
  rather than a grid including the edges: every test task is then the centre of one cell of
  the 10 x 10 partition the toy student also uses, and the degenerate corner (height 0,
  spacing 0: a wall of stumps) is not counted as a test.
* ``low-stumps-25``: the 25 centres of a 5 x 5 grid over stump heights 0 to 1 only (0.1,
  0.3, ..., 0.9; spacing 0.6, 1.8, ..., 5.4): the easy corner of the box, for the demo
  (``quickstart``), whose short runs cannot reach the higher stumps. Not a paper test set.

The sets ship as ``student_worker/data/test_sets.json``, written by
``python -m student_worker.test_sets``; a test checks the file equals the generator output.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from student_worker.data import DEFAULT_TEST_SET, TEST_SET_NAMES
from student_worker.envs.specs import TASK_HIGH, TASK_LOW

__all__ = [
    "DEFAULT_TEST_SET",
    "MASTERY_THRESHOLD",
    "TEST_SET_NAMES",
    "EvaluationResult",
    "episode_seeds",
    "evaluate",
    "generate_test_sets",
    "load_test_set",
    "write_test_sets",
]

MASTERY_THRESHOLD = 230.0
"""A task is mastered when the episode return is strictly greater than this."""


UNIFORM_50_SEED = 2019
"""Seed of the uniform test set (the year of the paper); changing it changes the benchmark."""

LOW_STUMPS_HIGH = 1.0
"""Highest stump of ``low-stumps-25``: the stumps a default walker that walks on flat
ground learns to cross within a demo's budget (higher ones take millions of steps)."""

_DATA_PACKAGE = "student_worker.data"
_DATA_FILE = "test_sets.json"

Policy = Callable[[np.ndarray], np.ndarray]


# ------------------------------------------------------------------------- test sets


def _uniform_50() -> np.ndarray:
    rng = np.random.default_rng(UNIFORM_50_SEED)
    return TASK_LOW + (TASK_HIGH - TASK_LOW) * rng.random((50, 2))


def _cell_centres(cells: int, height_high: float) -> np.ndarray:
    """Centres of a ``cells x cells`` partition of stump height [0, height_high] x the
    whole spacing range, stump height varying slowest."""
    # (width * (i + 1/2)) / cells rather than width * ((i + 1/2) / cells): 0.15, not
    # 0.15000000000000002.
    half_cells = np.arange(cells) + 0.5
    heights, spacings = np.meshgrid(
        TASK_LOW[0] + (height_high - TASK_LOW[0]) * half_cells / cells,
        TASK_LOW[1] + (TASK_HIGH[1] - TASK_LOW[1]) * half_cells / cells,
        indexing="ij",
    )
    return np.column_stack([heights.ravel(), spacings.ravel()])


def _grid_100() -> np.ndarray:
    return _cell_centres(10, float(TASK_HIGH[0]))


def _low_stumps_25() -> np.ndarray:
    return _cell_centres(5, LOW_STUMPS_HIGH)


def generate_test_sets() -> dict[str, np.ndarray]:
    """Compute every test set from its definition: name -> (n, 2) array of tasks.

    Columns are ``(stump_height, stump_spacing)``.
    """
    return {
        "uniform-50": _uniform_50(),
        "grid-100": _grid_100(),
        "low-stumps-25": _low_stumps_25(),
    }


def write_test_sets(path: str | Path) -> Path:
    """Write :func:`generate_test_sets` as JSON, one task per line; returns the path.

    Python's float repr round-trips exactly, so the file equals the generator output.
    """
    blocks = []
    for name, tasks in generate_test_sets().items():
        rows = ",\n".join(f"      {json.dumps(row)}" for row in tasks.tolist())
        blocks.append(f"    {json.dumps(name)}: [\n{rows}\n    ]")
    text = (
        "{\n"
        '  "columns": ["stump_height", "stump_spacing"],\n'
        '  "generator": "python -m student_worker.test_sets",\n'
        '  "test_sets": {\n' + ",\n".join(blocks) + "\n  }\n}\n"
    )
    json.loads(text)  # the hand layout must stay valid JSON
    path = Path(path)
    path.write_text(text)
    return path


def _shipped() -> dict[str, Any]:
    text = resources.files(_DATA_PACKAGE).joinpath(_DATA_FILE).read_text()
    data: dict[str, Any] = json.loads(text)
    return data


def load_test_set(name: str = DEFAULT_TEST_SET) -> np.ndarray:
    """The shipped test set ``name`` as a fresh ``(n, 2)`` float array of tasks."""
    sets = _shipped()["test_sets"]
    if name not in sets:
        raise ValueError(f"unknown test set {name!r}; available: {sorted(sets)}")
    return np.asarray(sets[name], dtype=np.float64).reshape(-1, 2)


# ------------------------------------------------------------------------ evaluation


@dataclass(frozen=True)
class EvaluationResult:
    """Outcome of :func:`evaluate`: one deterministic episode per test task."""

    tasks: np.ndarray
    """``(n, 2)`` tasks, ``(stump_height, stump_spacing)``, in evaluation order."""
    returns: np.ndarray
    """``(n,)`` undiscounted episode returns."""
    episode_lengths: np.ndarray
    """``(n,)`` number of steps of each episode."""
    seed: int
    """The seed the episode seeds were derived from."""

    @property
    def mastered(self) -> np.ndarray:
        """``(n,)`` booleans: return > :data:`MASTERY_THRESHOLD`."""
        return self.returns > MASTERY_THRESHOLD

    @property
    def percent_mastered(self) -> float:
        """% of the test tasks mastered, the paper's performance measure."""
        return 100.0 * float(np.mean(self.mastered)) if len(self.returns) else 0.0


def episode_seeds(seed: int, n: int) -> list[int]:
    """One reset seed per test episode, derived from ``seed``."""
    children = np.random.SeedSequence(seed).spawn(n)
    return [int(child.generate_state(1)[0]) for child in children]


def evaluate(
    policy: Policy,
    env: gym.Env[Any, Any],
    test_set: str | np.ndarray = DEFAULT_TEST_SET,
    *,
    seed: int = 0,
    max_episode_steps: int = 2000,
) -> EvaluationResult:
    """Run ``policy`` for one episode per task of ``test_set`` on ``env`` and score it.

    Args:
        policy: observation -> action; the caller makes it deterministic (e.g. the SAC
            actor's mean action).
        env: a Stump Tracks env (``gym.make("StumpTracks-v0", ...)``). Use a dedicated
            evaluation env: it is reseeded and left on the last test task.
        test_set: a shipped test set name or an ``(n, 2)`` array of tasks.
        seed: the episode seeds (hence the tracks) come from
            ``SeedSequence(seed).spawn(n)``, so the same policy, test set and seed give the
            same returns.
        max_episode_steps: a cap on top of the env's own ``TimeLimit`` (2000 steps for
            ``gym.make``), so an unwrapped env cannot loop forever.
    """
    tasks = load_test_set(test_set) if isinstance(test_set, str) else np.asarray(test_set, float)
    if tasks.ndim != 2 or tasks.shape[1] != 2:
        raise ValueError(f"test_set must have shape (n, 2), got {tasks.shape}")
    returns = np.zeros(len(tasks))
    lengths = np.zeros(len(tasks), dtype=np.int64)
    for i, (task, episode_seed) in enumerate(
        zip(tasks.tolist(), episode_seeds(seed, len(tasks)), strict=True)
    ):
        options = {"stump_height": task[0], "stump_spacing": task[1]}
        obs, _ = env.reset(seed=episode_seed, options=options)
        total, steps, done = 0.0, 0, False
        while not done and steps < max_episode_steps:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns[i], lengths[i] = total, steps
    return EvaluationResult(tasks=tasks.copy(), returns=returns, episode_lengths=lengths, seed=seed)


if __name__ == "__main__":
    # Regenerate the shipped data file (run from the repository root).
    out = Path(__file__).parent / "data" / _DATA_FILE
    print(f"wrote {write_test_sets(out)}")
