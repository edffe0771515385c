"""ALP against the whole history (AGAIN appendix A, Eq. 2) with a sub-linear 1-NN."""

import math

import numpy as np

from teacher_service.teachers.alp import ALP_WARMUP, BRUTE_FORCE_MAX, ALPHistory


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
    assert history._tree is not None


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
