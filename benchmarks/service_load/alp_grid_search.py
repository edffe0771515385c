"""The exact grid 1-NN of ``ALPHistory`` against its KD-tree search, in one process.

    .venv/bin/python benchmarks/service_load/alp_grid_search.py [--quick]

1. Per query: a history of ``n`` tasks (2k, 10k, 50k; uniform in a box, and Gaussian
   blobs clipped to it), then 2,000 queries, each searched by the grid (with its fall
   back to the tree where the grid cannot decide) and by the tree-plus-tail reference,
   interleaved, min of 3 passes. Dimensions past ``GRID_MAX_DIM`` (where the history
   itself keeps to the tree) get a grid built here, to show why the limit is where it is.
2. Per report: 20,000 episodes of ``alp`` then ``add`` (what ALP-GMM does per report),
   amortised rebuilds of tree and grid included, with the grid and with it switched off
   (``GRID_MAX_DIM = 0``: the tree-only search of before), min of 2 runs each.

Prints the CPU model, then microseconds of CPU time and the ratios tree / grid.
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from student_worker.hardware import describe
from teacher_service.teachers import alp

QUERIES = 2000


def draw(rng: np.random.Generator, kind: str, count: int, dim: int) -> np.ndarray:
    high = np.linspace(3.0, 6.0, dim)  # a box like the walker's, not a unit cube
    if kind == "uniform":
        return rng.uniform(0.0, high, size=(count, dim))
    centres = rng.uniform(0.0, high, size=(8, dim))
    picks = centres[rng.integers(len(centres), size=count)]
    return np.clip(rng.normal(picks, 0.1 * high), 0.0, high)  # clipped: corner duplicates


def history_of(tasks: np.ndarray) -> alp.ALPHistory:
    """A history filled as a run fills it: its grid (if any) built on the first search
    past BRUTE_FORCE_MAX, then filled point by point and re-sized when crowded."""
    history = alp.ALPHistory(tasks.shape[1])
    for i, task in enumerate(tasks):
        if i == alp.BRUTE_FORCE_MAX + 1:
            history.alp(task, 0.5)
        history.add(task, 0.5, 0.0)
    return history


def per_query(dim: int, n: int, kind: str) -> tuple[float, float, float]:
    rng = np.random.default_rng(dim * 1000 + n)
    history = history_of(draw(rng, kind, n, dim))
    grid = history._grid if history._grid is not None else alp._Grid(history.tasks)
    queries = draw(rng, kind, QUERIES, dim)

    def by_grid() -> float:
        t0 = time.process_time()
        for q in queries:
            j = grid.nearest(q.tolist())
            if j < 0:
                j = history._nearest_by_tree(q)
        return time.process_time() - t0

    def by_tree() -> float:
        t0 = time.process_time()
        for q in queries:
            history._nearest_by_tree(q)
        return time.process_time() - t0

    grid_t, tree_t = [], []
    for _ in range(3):
        grid_t.append(by_grid())
        tree_t.append(by_tree())
    answered = sum(grid.nearest(q.tolist()) >= 0 for q in queries) / QUERIES
    return min(grid_t) / QUERIES * 1e6, min(tree_t) / QUERIES * 1e6, answered


def per_report(dim: int, kind: str, episodes: int, grid_max_dim: int) -> float:
    rng = np.random.default_rng(dim)
    tasks, rewards = draw(rng, kind, episodes, dim), rng.random(episodes)
    saved = alp.GRID_MAX_DIM
    alp.GRID_MAX_DIM = grid_max_dim
    try:
        history = alp.ALPHistory(dim)
        t0 = time.process_time()
        for task, reward in zip(tasks, rewards, strict=True):
            history.add(task, reward, history.alp(task, reward))
        return (time.process_time() - t0) / episodes * 1e6
    finally:
        alp.GRID_MAX_DIM = saved


def main() -> None:
    quick = "--quick" in sys.argv
    print(describe())
    print(f"GRID_MAX_DIM = {alp.GRID_MAX_DIM}, BRUTE_FORCE_MAX = {alp.BRUTE_FORCE_MAX}")
    print("\nper query, CPU us (min of 3 passes of 2,000 queries); ratio = tree / grid")
    cases = [(2, "uniform"), (2, "blobs"), (5, "uniform"), (5, "blobs")]
    cases += [(d, "uniform") for d in (1, 3, 4, 6)]
    for dim, kind in cases:
        for n in (2_000, 10_000) if quick else (2_000, 10_000, 50_000):
            if dim in (1, 3, 4, 6) and n != 10_000:
                continue
            grid_us, tree_us, answered = per_query(dim, n, kind)
            print(
                f"dim {dim} {kind:7} n {n:6}: grid {grid_us:6.1f}  tree {tree_us:6.1f}  "
                f"ratio {tree_us / grid_us:4.2f}  (grid settles {answered:.1%})"
            )
    episodes = 5_000 if quick else 20_000
    print(f"\nper report (alp + add), CPU us, mean over {episodes:,} episodes, min of 2")
    for dim, kind in ((2, "uniform"), (2, "blobs"), (3, "uniform"), (5, "uniform")):
        with_grid, tree_only = [], []
        for _ in range(2):
            with_grid.append(per_report(dim, kind, episodes, alp.GRID_MAX_DIM))
            tree_only.append(per_report(dim, kind, episodes, 0))
        g, t = min(with_grid), min(tree_only)
        print(f"dim {dim} {kind:7}: with grid {g:6.1f}  tree only {t:6.1f}  ratio {t / g:4.2f}")


if __name__ == "__main__":
    main()
