"""CurriculumWrapper on the real walker against a real teacher service (SQLite on disk).

What is proved: every episode that ends is reported exactly once with its own return and
task; a cut episode is not reported and its task is rerun; bad configuration is refused
with an error naming the problem; a kill -9 and restart of ``classroom serve`` mid-training
loses and doubles nothing; Sync and Async vector envs count the same way.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
from student_worker.envs import ENV_ID
from student_worker.wrappers import CurriculumConfigError, CurriculumWrapper
from teacher_service.client import TeacherClient
from teacher_service.teachers import make_teacher
from teacher_service.testing import running_service
from tests.teacher_service.test_service_restart import Serve

NAMES = ["stump_height", "stump_spacing"]
LOW, HIGH = [0.0, 0.0], [3.0, 6.0]
FAST = {"fit_rate": 10, "max_components": 3, "em_max_iter": 20}
REWARDS = (-150.0, 350.0)
STEPS = 30  # a short TimeLimit: many episodes in few steps (random walkers rarely fall)


def walker(max_episode_steps: int = STEPS) -> gym.Env[Any, Any]:
    return gym.make(ENV_ID, max_episode_steps=max_episode_steps)


def classroom(client: TeacherClient, algorithm: str = "alp-gmm", students=("s",)) -> None:
    client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
    for i, student in enumerate(students):
        hyper = FAST if algorithm == "alp-gmm" else None
        client.add_student("walker", student, algorithm, seed=i + 1, hyperparameters=hyper)


def train(env: CurriculumWrapper, steps: int, seed: int) -> list[dict[str, Any]]:
    """Random actions for ``steps`` steps; one record per episode that ended."""
    env.action_space.seed(seed)
    _, info = env.reset(seed=seed)
    ended: list[dict[str, Any]] = []
    episode_return = 0.0
    for _ in range(steps):
        # The env runs the task the wrapper says it runs.
        assert env.unwrapped.task == tuple(info["task"][n] for n in NAMES)  # type: ignore[attr-defined]
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        episode_return += float(reward)
        if terminated or truncated:
            ended.append(
                {
                    "task_id": info["task_id"],
                    "task": [info["task"][n] for n in NAMES],
                    "return": episode_return,
                    "teacher_episodes": info["teacher_episodes"],
                }
            )
            episode_return = 0.0
            _, info = env.reset()
    return ended


def replay_alp_gmm(ended: list[dict[str, Any]], seed: int = 1) -> None:
    """The service's tasks are exactly what a local teacher fed the same returns proposes:
    no report lost, none applied twice, in order."""
    local = make_teacher("alp-gmm", LOW, HIGH, seed=seed, reward_range=REWARDS, **FAST)
    for record in ended:
        np.testing.assert_array_equal(local.sample_task(), record["task"])
        local.update(np.asarray(record["task"]), record["return"])


@pytest.mark.parametrize("prefetch", [True, False], ids=["prefetch", "sample-at-reset"])
def test_every_ended_episode_is_reported_once_with_its_return(
    tmp_path: Path, prefetch: bool
) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        classroom(client)
        env = CurriculumWrapper(walker(), client, "walker", "s", prefetch=prefetch)
        ended = train(env, 600, seed=0)
        assert len(ended) >= 15
        student = client.get_student("walker", "s")
        assert student.episodes == len(ended) == env.reported
        assert student.outstanding_tasks == 1  # the episode running now
        assert [r["teacher_episodes"] for r in ended] == list(range(1, len(ended) + 1))
        assert len({r["task_id"] for r in ended}) == len(ended)
        view = client.curriculum("walker", "s", recent=len(ended))
        assert view.recent_rewards.tolist() == pytest.approx([r["return"] for r in ended])
        assert view.recent_tasks.tolist() == [r["task"] for r in ended]
        replay_alp_gmm(ended)
        env.close()


@pytest.mark.parametrize("prefetch", [True, False], ids=["prefetch", "sample-at-reset"])
def test_a_reset_that_cuts_an_episode_reruns_its_task_and_reports_nothing(
    tmp_path: Path, prefetch: bool
) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        classroom(client, "random")
        env = CurriculumWrapper(
            walker(max_episode_steps=20), client, "walker", "s", prefetch=prefetch
        )
        _, first = env.reset(seed=1)
        for _ in range(5):
            env.step(env.action_space.sample())
        _, again = env.reset()  # cut: the trainer restarts its loop mid-episode
        assert again["task_id"] == first["task_id"] and again["task"] == first["task"]
        assert env.cut == 1 and client.get_student("walker", "s").episodes == 0
        returns, done = [], False
        while not done:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            returns.append(float(reward))
            done = terminated or truncated
        assert info["task_id"] == first["task_id"] and info["teacher_episodes"] == 1
        student = client.get_student("walker", "s")
        # With prefetch the report brought the next task, outstanding until it runs.
        assert student.episodes == 1 and student.outstanding_tasks == int(prefetch)
        # The return reported is the new episode's alone, not the cut one's steps too.
        assert client.curriculum("walker", "s").recent_rewards[0] == pytest.approx(sum(returns))
        _, nxt = env.reset()
        assert nxt["task_id"] != first["task_id"]
        assert client.get_student("walker", "s").outstanding_tasks == 1
        env.close()


def test_bad_configuration_is_refused_naming_the_problem(tmp_path: Path) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        classroom(client, "random")
        with pytest.raises(CurriculumConfigError, match="no classroom 'nope'"):
            CurriculumWrapper(walker(), client, "nope", "s")
        with pytest.raises(CurriculumConfigError, match="no student 'ghost'"):
            CurriculumWrapper(walker(), client, "walker", "ghost")
        client.create_classroom("renamed", LOW, HIGH, names=["height", "spacing"])
        client.add_student("renamed", "s", "random", seed=1)
        with pytest.raises(CurriculumConfigError, match=r"not the classroom's dimension\(s\) "):
            CurriculumWrapper(walker(), client, "renamed", "s")
        # Stump heights of 5 to 6 terrain steps: a task the walker refuses.
        client.create_classroom("too-tall", [5.0, 0.0], [6.0, 6.0], names=NAMES)
        client.add_student("too-tall", "s", "random", seed=1)
        env = CurriculumWrapper(walker(), client, "too-tall", "s")
        with pytest.raises(CurriculumConfigError, match=r"refused task .*stump_height"):
            env.reset()
        with pytest.raises(CurriculumConfigError, match=r"sets \['stump_height'\]"):
            CurriculumWrapper(walker(), client, "walker", "s").reset(options={"stump_height": 1})


def test_apply_task_maps_the_classroom_onto_the_env(tmp_path: Path) -> None:
    """Dimension names of the classroom's own choosing, set by the user's ``apply_task``."""
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        client.create_classroom("renamed", LOW, HIGH, names=["height", "spacing"])
        client.add_student("renamed", "s", "random", seed=1)
        seen: list[dict[str, float]] = []

        def apply_task(env: gym.Env[Any, Any], values: dict[str, float]) -> None:
            seen.append(values)
            env.unwrapped.set_task(values["height"], values["spacing"])  # type: ignore[attr-defined]

        env = CurriculumWrapper(walker(), client, "renamed", "s", apply_task=apply_task)
        _, info = env.reset(seed=0)
        assert seen == [info["task"]]
        assert env.unwrapped.task == (info["task"]["height"], info["task"]["spacing"])  # type: ignore[attr-defined]
        env.close()


class KillAndRestart(threading.Thread):
    """Kill -9 ``server`` once ``reported()`` reaches 8 (whatever the trainer is doing:
    stepping, sampling or reporting), and start it again on the same address and file
    only once ``retries()`` is positive: the client's calls outlasted the channel's own
    retries, so the wrapper's reconnect is what rides it out."""

    def __init__(
        self, server: Serve, db: Path, reported: Callable[[], int], retries: Callable[[], int]
    ) -> None:
        super().__init__()
        self.server, self.db, self.reported, self.retries = server, db, reported, retries
        self.restarted = threading.Event()
        self.failures: list[BaseException] = []

    def run(self) -> None:
        try:
            while self.reported() < 8:
                threading.Event().wait(0.005)
            self.server.kill9()
            while self.retries() == 0:
                threading.Event().wait(0.01)
            self.server = Serve(self.db, self.server.address)
        except BaseException as error:
            self.failures.append(error)
        finally:
            self.restarted.set()

    def finished(self) -> Serve:
        """Wait for it; the server now running (the restarted one)."""
        self.join(120)
        assert not self.failures, self.failures
        assert self.restarted.is_set()
        return self.server


def test_kill_9_of_the_service_mid_training_loses_and_doubles_nothing(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    server = Serve(db)
    address = server.address
    with TeacherClient(address, timeout=30) as client:
        client.wait_ready(30)
        classroom(client)
    env = CurriculumWrapper(walker(), address, "walker", "s", reconnect_timeout_s=120)
    killer = KillAndRestart(server, db, lambda: env.reported, lambda: env.retries)
    killer.start()
    ended = train(env, 1400, seed=3)
    server = killer.finished()
    assert env.retries > 0
    assert len(ended) > 8 + 5  # trained on well after the restart
    with TeacherClient(address, timeout=30) as client:
        student = client.get_student("walker", "s")
        assert student.episodes == len(ended) == env.reported
        assert student.outstanding_tasks == 1
    replay_alp_gmm(ended)
    env.close()
    code, _ = server.terminate()
    assert code == 0


def _sub_env(address: str | TeacherClient, student: str) -> CurriculumWrapper:
    """A vector sub-env: made in its own process (AsyncVectorEnv), with its own connection."""
    from teacher_service.threads import limit_threads

    limit_threads(1, include_torch=False)  # the walker is numpy and Box2D, no torch
    return CurriculumWrapper(walker(), address, "walker", student)


def _run_vector(envs: gym.vector.VectorEnv, steps: int) -> int:
    envs.action_space.seed(0)
    envs.reset(seed=0)
    ended = 0
    for _ in range(steps):
        _, _, terminated, truncated, info = envs.step(envs.action_space.sample())
        ended += int(np.sum(terminated | truncated))
        # Every sub-env that ended reported: the teacher's count is in its info.
        done = terminated | truncated
        if done.any():
            assert info["_teacher_episodes"][done].all()
    return ended


@pytest.mark.parametrize("shared", [True, False], ids=["one-student", "a-student-each"])
def test_sync_vector_env_counts_every_episode_once(tmp_path: Path, shared: bool) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        students = ["s"] if shared else ["s0", "s1", "s2"]
        classroom(client, "random", students)
        address = client.address
        fns = [functools.partial(_sub_env, address, students[i % len(students)]) for i in range(3)]
        envs = gym.vector.SyncVectorEnv(fns)
        ended = _run_vector(envs, 150)
        envs.close()
        counts = [client.get_student("walker", s).episodes for s in students]
        assert sum(counts) == ended >= 3 * (150 // (STEPS + 1)) - 3
        if not shared:
            assert all(c > 0 for c in counts)


def test_async_vector_env_sub_processes_hold_their_own_connections(tmp_path: Path) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        classroom(client, "random", ["s0", "s1"])
        address = client.address
        # The third sub-env gets a client object: it pickles as its configuration and
        # reconnects in the sub-process.
        fns = [functools.partial(_sub_env, address, s) for s in ("s0", "s1")]
        fns.append(functools.partial(_sub_env, client, "s0"))
        # spawn: a sub-process forked from a process with live gRPC threads is unsafe.
        envs = gym.vector.AsyncVectorEnv(fns, context="spawn")
        ended = _run_vector(envs, 100)
        envs.close()
        counts = [client.get_student("walker", s).episodes for s in ("s0", "s1")]
        assert sum(counts) == ended and all(c > 0 for c in counts)
