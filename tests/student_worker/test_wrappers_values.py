"""CurriculumWrapper with a value function: a Self-Paced student's wrapper reports each
episode's steps and initial observation, and answers the service's value requests."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
from student_worker.envs import ENV_ID
from student_worker.wrappers import CurriculumConfigError, CurriculumWrapper
from teacher_service.teachers import make_teacher
from teacher_service.teachers.base import EpisodeData
from teacher_service.testing import running_service

NAMES = ["stump_height", "stump_spacing"]
LOW, HIGH = [0.0, 0.0], [3.0, 6.0]
REWARDS = (-150.0, 350.0)
SP = {"sp_update_frequency": 40, "sp_update_offset": 40, "initial_mean": [0.3, 0.7]}


class ContextEnv(gym.Env[np.ndarray, np.ndarray]):
    """A contextual env whose observation holds its task (as SPDL's envs do), shaped
    (2, 2) to check that ``value_fn`` gets the space's shape; episodes of 1-6 steps."""

    observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2, 2), dtype=np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)
    task_option_keys = tuple(NAMES)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        assert options is not None
        self.task = np.array([options[n] for n in NAMES])
        self.left = 1 + int(self.task[0] * 2 + self.task[1]) % 6
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([[self.task[0], self.task[1]], [self.left, 1.0]])

    def step(self, action: np.ndarray) -> Any:
        self.left -= 1
        return self._obs(), 1.0, self.left == 0, False, {}


def critic(observations: np.ndarray) -> np.ndarray:
    """Values of (n, 2, 2) initial observations: high near task (2.5, 1)."""
    tasks = observations[:, 0, :]
    return np.exp(-np.sum((tasks - [2.5, 1.0]) ** 2, axis=1))


def test_the_wrapper_answers_value_requests_with_its_value_fn() -> None:
    shapes = []

    def value_fn(observations: np.ndarray) -> np.ndarray:
        shapes.append(observations.shape)
        return critic(observations)

    with running_service() as (_, client):
        client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
        client.add_student("walker", "s", "self-paced", seed=3, hyperparameters=SP)
        env = CurriculumWrapper(ContextEnv(), client, "walker", "s", value_fn=value_fn)
        local = make_teacher("self-paced", LOW, HIGH, 3, REWARDS, **SP)
        obs, info = env.reset()
        for _ in range(150):
            task = local.sample_task()
            assert [info["task"][n] for n in NAMES] == task.tolist()
            initial, steps, done = obs, 0, False
            while not done:
                obs, _, terminated, truncated, info = env.step(env.action_space.sample())
                steps, done = steps + 1, terminated or truncated
            episode = EpisodeData(steps, initial.ravel())
            wanted = local.value_request(episode)
            values = None if wanted is None else critic(wanted.reshape(-1, 2, 2))
            local.update_episode(task, float(steps), EpisodeData(steps, initial.ravel(), values))
            obs, info = env.reset()
        env.close()
        assert shapes and all(s[1:] == (2, 2) for s in shapes)
        assert len(shapes) == local.iterations > 5
        state = client.curriculum("walker", "s").state
        assert state == local.curriculum_state()
        assert state.gaussians[0].mean != tuple(np.array(HIGH) * [0.3, 0.7])  # it moved


def test_without_value_fn_the_wrapper_says_what_to_pass() -> None:
    with running_service() as (_, client):
        client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
        client.add_student("walker", "s", "self-paced", seed=3, hyperparameters=SP)
        env = CurriculumWrapper(ContextEnv(), client, "walker", "s")
        env.reset()
        with pytest.raises(CurriculumConfigError, match="value_fn"):
            for _ in range(10):
                env.step(env.action_space.sample())
        env.close()


def test_the_walker_s_initial_observations_reach_the_value_fn() -> None:
    """The real walker: 24-value observations, a 30-step TimeLimit."""
    asked = []

    def value_fn(observations: np.ndarray) -> np.ndarray:
        asked.append(observations.copy())
        return observations[:, 0]  # the hull angle, say

    with running_service() as (_, client):
        client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
        hyper = {"sp_update_frequency": 90, "sp_update_offset": 90}
        client.add_student("walker", "s", "self-paced", seed=1, hyperparameters=hyper)
        env = CurriculumWrapper(
            gym.make(ENV_ID, max_episode_steps=30), client, "walker", "s", value_fn=value_fn
        )
        env.action_space.seed(0)
        first, _ = env.reset(seed=0)
        for _ in range(200):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        env.close()
        assert len(asked) >= 2 and asked[0].shape[1:] == first.shape == (24,)
        np.testing.assert_array_equal(asked[0][0], first)  # the first episode's reset
        assert client.curriculum("walker", "s").state.extra["updates"] == len(asked)
