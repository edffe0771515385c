"""Stump Tracks test sets and deterministic evaluation (the reference, "Stump Tracks")."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
from student_worker import test_sets
from student_worker.envs import TASK_HIGH, TASK_LOW
from student_worker.test_sets import (
    DEFAULT_TEST_SET,
    MASTERY_THRESHOLD,
    EvaluationResult,
    episode_seeds,
    evaluate,
    generate_test_sets,
    load_test_set,
)

SHIPPED = Path(test_sets.__file__).parent / "data" / "test_sets.json"


def _zero_policy(obs: np.ndarray) -> np.ndarray:
    return np.zeros(4, dtype=np.float32)


def test_shipped_file_equals_generator_output(tmp_path: Path) -> None:
    generated = generate_test_sets()
    for name, tasks in generated.items():
        np.testing.assert_array_equal(load_test_set(name), tasks)
    # Byte for byte too, so regenerating never produces a spurious diff.
    assert test_sets.write_test_sets(tmp_path / "sets.json").read_text() == SHIPPED.read_text()
    assert sorted(json.loads(SHIPPED.read_text())["test_sets"]) == sorted(test_sets.TEST_SET_NAMES)


def test_uniform_50_is_the_default_and_lies_in_the_box() -> None:
    tasks = load_test_set()
    assert DEFAULT_TEST_SET == "uniform-50"
    assert tasks.shape == (50, 2)
    assert np.all(tasks >= TASK_LOW) and np.all(tasks <= TASK_HIGH)
    assert len(np.unique(tasks, axis=0)) == 50
    # Spread over the box, not bunched in a corner.
    assert np.all(tasks.min(axis=0) < 0.2 * TASK_HIGH)
    assert np.all(tasks.max(axis=0) > 0.8 * TASK_HIGH)


def test_grid_100_is_the_10_by_10_cell_centres() -> None:
    tasks = load_test_set("grid-100")
    assert tasks.shape == (100, 2)
    np.testing.assert_allclose(np.unique(tasks[:, 0]), 0.15 + 0.3 * np.arange(10))
    np.testing.assert_allclose(np.unique(tasks[:, 1]), 0.3 + 0.6 * np.arange(10))
    assert len(np.unique(tasks, axis=0)) == 100


def test_low_stumps_25_is_the_5_by_5_cell_centres_below_height_1() -> None:
    tasks = load_test_set("low-stumps-25")
    assert tasks.shape == (25, 2)
    np.testing.assert_allclose(np.unique(tasks[:, 0]), 0.1 + 0.2 * np.arange(5))
    np.testing.assert_allclose(np.unique(tasks[:, 1]), 0.6 + 1.2 * np.arange(5))
    assert len(np.unique(tasks, axis=0)) == 25


def test_load_returns_a_fresh_array_and_rejects_unknown_names() -> None:
    tasks = load_test_set()
    tasks[:] = -1.0
    assert load_test_set().min() >= 0.0
    with pytest.raises(ValueError, match="unknown test set 'nope'"):
        load_test_set("nope")


def test_episode_seeds_are_derived_and_distinct() -> None:
    seeds = episode_seeds(3, 10)
    assert seeds == episode_seeds(3, 10)
    assert len(set(seeds)) == 10
    assert seeds != episode_seeds(4, 10)
    assert episode_seeds(3, 4) == seeds[:4]  # spawning is prefix-stable


def test_evaluate_zero_policy_is_reproducible_and_masters_nothing() -> None:
    env = gym.make("StumpTracks-v0")
    tasks = load_test_set()[:3]
    first = evaluate(_zero_policy, env, tasks, seed=1)
    second = evaluate(_zero_policy, gym.make("StumpTracks-v0"), tasks, seed=1)
    assert isinstance(first, EvaluationResult)
    np.testing.assert_array_equal(first.returns, second.returns)
    np.testing.assert_array_equal(first.episode_lengths, second.episode_lengths)
    np.testing.assert_array_equal(first.tasks, tasks)
    assert first.returns.shape == (3,)
    assert first.percent_mastered == 0.0
    assert not first.mastered.any()
    # Reusing the same env gives the same answer: episodes do not depend on history.
    again = evaluate(_zero_policy, env, tasks, seed=1)
    np.testing.assert_array_equal(again.returns, first.returns)


def test_evaluate_seed_changes_the_tracks() -> None:
    env = gym.make("StumpTracks-v0")
    tasks = np.array([[1.0, 1.0], [2.0, 3.0]])
    a = evaluate(_zero_policy, env, tasks, seed=1)
    b = evaluate(_zero_policy, env, tasks, seed=2)
    assert not np.array_equal(a.returns, b.returns)


def test_evaluate_counts_a_mastered_task() -> None:
    # Gymnasium's hand-written walker crosses the easiest track (tiny stumps, wide gaps) on
    # some starts, not all (it is not robust to the random initial push): seed 1 is one.
    controller = BipedalWalkerHeuristics()
    result = evaluate(
        controller.step_heuristic,
        gym.make("StumpTracks-v0"),
        np.array([[0.0, 6.0]]),
        seed=1,
    )
    assert result.returns[0] > MASTERY_THRESHOLD
    assert result.percent_mastered == 100.0


def test_mastery_is_strictly_above_230() -> None:
    result = EvaluationResult(
        tasks=np.zeros((3, 2)),
        returns=np.array([230.0, 230.01, -100.0]),
        episode_lengths=np.array([1, 1, 1]),
        seed=0,
    )
    np.testing.assert_array_equal(result.mastered, [False, True, False])
    assert result.percent_mastered == pytest.approx(100 / 3)


def test_evaluate_stops_unwrapped_env_at_the_step_cap() -> None:
    # A raw env has no TimeLimit; the cap keeps evaluation finite.
    env = gym.make("StumpTracks-v0").unwrapped
    result = evaluate(_zero_policy, env, np.array([[0.0, 6.0]]), seed=0, max_episode_steps=30)
    assert result.episode_lengths[0] == 30


def test_evaluate_rejects_badly_shaped_test_sets() -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        evaluate(_zero_policy, gym.make("StumpTracks-v0"), np.zeros((3, 3)))
