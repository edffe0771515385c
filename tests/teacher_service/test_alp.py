"""ALP against the whole history (AGAIN appendix A, Eq. 2) with a sub-linear 1-NN."""

import math

import numpy as np
import pytest

from teacher_service.teachers import alp
from teacher_service.teachers.alp import ALP_WARMUP, BRUTE_FORCE_MAX, GRID_MAX_DIM, ALPHistory


def brute_force_alp(tasks, rewards, task, reward):
    if len(tasks) <= ALP_WARMUP:
        return 0.0
    distances = np.linalg.norm(np.asarray(tasks) - task, axis=1)
    return abs(reward - rewards[int(np.argmin(distances))])


def test_alp_matches_exact_nearest_neighbour_across_rebuilds():
    rng = np.random.default_rng(0)
    history = ALPHistory(2)
    tasks, rewards = [], []
    for _ in range(3000):
        task = rng.uniform([0, 0], [3, 6])
        reward = float(rng.random())
        expected = brute_force_alp(tasks, rewards, task, reward)
        got = history.alp(task, reward)
        assert got == expected
        history.add(task, reward, got)
        tasks.append(task)
        rewards.append(reward)
    assert len(history) == 3000


def test_unindexed_tail_stays_sublinear():
    rng = np.random.default_rng(1)
    history = ALPHistory(3)
    for n in range(1, 20_001):
        history.add(rng.random(3), 0.5, 0.0)
        tail = len(history) - history._indexed
        assert tail <= max(64, 4 * math.isqrt(n)) + 1
    # Tree and grid are both built when a search first needs them.
    assert history._tree is None and history._grid is None
    history.alp(rng.random(3), 0.5)
    assert history._grid is not None


def test_first_entries_have_zero_alp():
    history = ALPHistory(1)
    for i in range(ALP_WARMUP):
        assert history.alp(np.array([0.1 * i]), 1.0) == 0.0
        history.add(np.array([0.1 * i]), 0.0, 0.0)
    history.add(np.array([0.9]), 0.0, 0.0)
    assert history.alp(np.array([0.5]), 1.0) == 1.0


def test_state_round_trip_keeps_answers():
    rng = np.random.default_rng(2)
    history = ALPHistory(2)
    for _ in range(777):
        history.add(rng.random(2), float(rng.random()), 0.0)
    clone = ALPHistory.from_state(2, history.to_state())
    for _ in range(500):
        task, reward = rng.random(2), float(rng.random())
        assert clone.alp(task, reward) == history.alp(task, reward)
        history.add(task, reward, 0.0)
        clone.add(task, reward, 0.0)


def test_the_short_history_scan_picks_the_reference_neighbour_ties_included():
    """Up to BRUTE_FORCE_MAX points a whole-history scan replaces the KD-tree query; it
    must choose exactly the neighbour of the tree-plus-tail search, also among exact
    duplicates (tasks clipped onto the box's corners and edges) and near-ties."""
    rng = np.random.default_rng(3)
    history = ALPHistory(2)
    low, high = np.array([0.0, 0.0]), np.array([3.0, 6.0])
    checked = 0
    while len(history) < BRUTE_FORCE_MAX + 200:
        # Wide draws clipped to the box: many exact duplicates on corners and edges.
        task = np.minimum(np.maximum(rng.normal([1.5, 3.0], [2.5, 5.0]), low), high)
        if rng.random() < 0.05 and len(history) > 0:  # a near-tie: an old point, nudged
            task = history.tasks[rng.integers(len(history))] * (1 + 1e-15)
        if len(history) > ALP_WARMUP:
            assert history._nearest(task) == history._nearest_by_tree(task)
            checked += 1
        history.add(task, float(rng.random()), 0.0)
    duplicates = len(history) - len({tuple(t) for t in history.tasks.tolist()})
    assert duplicates > 50 and checked > BRUTE_FORCE_MAX


# --- The grid search of long histories (past BRUTE_FORCE_MAX): exactly the reference.


def uniform(rng, dim):
    return rng.uniform(0.0, 3.0, dim)


BLOB_CENTRES = np.array([[0.3, 2.9, 1.5, 0.1, 2.0], [2.5, 0.5, 2.8, 1.0, 0.2]])


def blobs(rng, dim):
    """Gaussian blobs clipped to the box [0, 3]^dim: many exact duplicates at its corners."""
    centre = BLOB_CENTRES[rng.integers(len(BLOB_CENTRES)), :dim]
    return np.clip(rng.normal(centre, 0.8), 0.0, 3.0)


def lattice(rng, dim):
    """Points of a coarse lattice: exact duplicates and many equidistant ties."""
    return rng.integers(0, 12, dim) * 0.25


def check_against_reference(history, draw, rng, size):
    """Fill ``history`` up to ``size``; every search past BRUTE_FORCE_MAX (the next task,
    an old one nudged, a point off the box) must pick the reference's neighbour."""
    settled = searched = 0
    while len(history) < size:
        task = draw(rng, history.dim)
        if len(history) > BRUTE_FORCE_MAX:
            queries = [task]
            if rng.random() < 0.05:  # a near-tie: an old point, nudged
                queries.append(history.tasks[rng.integers(len(history))] * (1 + 1e-15))
            if rng.random() < 0.02:  # off the box the grid was sized on
                queries.append(rng.normal(1.5, 5.0, history.dim))
            for query in queries:
                assert history._nearest(query) == history._nearest_by_tree(query)
                searched += 1
                grid = history._grid
                if grid is not None and grid.nearest(query.tolist()) >= 0:
                    settled += 1
        history.add(task, float(rng.random()), 0.0)
    return settled, searched


@pytest.mark.parametrize("dim", [1, 2])
@pytest.mark.parametrize("draw", [uniform, blobs, lattice])
def test_grid_search_picks_the_reference_neighbour(dim, draw):
    rng = np.random.default_rng([dim, len(draw.__name__)])
    history = ALPHistory(dim)
    # 8,000 points: the grid built from 1,025 and grown to 8,000, 7,000 searches checked.
    settled, searched = check_against_reference(history, draw, rng, 8_000)
    assert history._grid is not None and searched > 6_900
    if draw is uniform:
        assert settled > 0.95 * searched  # the grid, not the tree, answers
    duplicates = len(history) - len({tuple(t) for t in history.tasks.tolist()})
    if draw is not uniform:
        assert duplicates > 400


def test_past_grid_max_dim_the_tree_answers_and_a_grid_would_agree():
    """5-D histories keep to the tree (GRID_MAX_DIM); the grid itself, built here over
    a 5-D history, still answers only what the reference answers."""
    assert GRID_MAX_DIM < 5
    rng = np.random.default_rng(5)
    history = ALPHistory(5)
    check_against_reference(history, blobs, rng, 4000)
    assert history._grid is None
    for draw in (uniform, blobs, lattice):
        history = ALPHistory(5)
        for _ in range(10_000):
            history.add(draw(rng, 5), 0.5, 0.0)
        grid = alp._Grid(history.tasks)
        settled = 0
        for _ in range(1000):
            query = draw(rng, 5) if rng.random() < 0.9 else rng.normal(1.5, 5.0, 5)
            j = grid.nearest(query.tolist())
            if j >= 0:
                assert j == history._nearest_by_tree(query)
                settled += 1
        assert settled > (500 if draw is uniform else 0)


def test_the_grid_stays_exact_as_the_box_grows():
    """The grid is sized on the first points; later ones far outside it land in its
    boundary cells (clamped), and searches there stay exact."""
    rng = np.random.default_rng(7)
    history = ALPHistory(2)
    for _ in range(BRUTE_FORCE_MAX + 10):
        history.add(rng.uniform(0.0, 0.1, 2), 0.5, 0.0)
    history.alp(np.zeros(2), 0.5)  # the grid is sized on a box 0.1 wide
    size = history._grid.h
    wide = lambda rng, dim: rng.uniform(-3.0, 3.0, dim)  # noqa: E731
    settled, searched = check_against_reference(history, wide, rng, 6000)
    for query in ([1e6, -1e6], [0.05, 1e9], [-1e-300, 0.0], [1e300, -1e300]):
        query = np.array(query)
        assert history._nearest(query) == history._nearest_by_tree(query)
    assert history._grid.h < size or settled > 0.5 * searched


def test_grid_search_survives_a_state_round_trip():
    """The grid is derived: a restored history (the four stored arrays, as stores were
    written before) builds its own and answers as the original and the reference do."""
    rng = np.random.default_rng(8)
    history = ALPHistory(2)
    check_against_reference(history, blobs, rng, 5000)
    state = history.to_state()
    assert set(state) == {"tasks", "rewards", "alps", "indexed"}
    clone = ALPHistory.from_state(2, state)
    assert clone._grid is None  # built on the first search
    for _ in range(3000):
        task, reward = blobs(rng, 2), float(rng.random())
        assert clone.alp(task, reward) == history.alp(task, reward)
        assert clone._nearest(task) == clone._nearest_by_tree(task)
        history.add(task, reward, 0.0)
        clone.add(task, reward, 0.0)
    assert clone._grid is not None


def test_a_non_finite_task_turns_the_grid_off():
    rng = np.random.default_rng(9)
    history = ALPHistory(2)
    for _ in range(BRUTE_FORCE_MAX + 50):
        history.add(rng.random(2), 0.5, 0.0)
    task = rng.random(2)
    assert history._nearest(task) == history._nearest_by_tree(task)
    history.add(np.array([np.nan, 0.5]), 0.5, 0.0)
    assert history._grid is None
    task = rng.random(2)
    assert history._nearest(task) == history._nearest_by_tree(task)
