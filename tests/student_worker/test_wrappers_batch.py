"""CurriculumWrapper with an EpisodeBatch: the sub-envs of a SyncVectorEnv that share one
student send the episodes that ended together as one EpisodeResults message.

What is proved, on the real walker against a real service: every ended episode is reported
exactly once with its own return, in fewer messages than episodes, and the service's tasks,
returns and curriculum are those of the same run reported one by one (ALP-GMM; Self-Paced
with value requests; setter-solver with ``is_success``); a cut episode is not reported;
``close`` sends what waits; SAME_STEP autoreset works in batches of one; a kill -9 and
restart of ``classroom serve`` loses and doubles nothing; a batch refuses another process.
"""

from __future__ import annotations

import copy
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from student_worker.episode_batch import EpisodeBatch
from student_worker.wrappers import CurriculumConfigError, CurriculumWrapper
from teacher_service.client import TeacherClient
from teacher_service.testing import running_service
from tests.student_worker import test_wrappers_success as success_case
from tests.student_worker import test_wrappers_values as values_case
from tests.student_worker.test_wrappers import (
    FAST,
    HIGH,
    LOW,
    NAMES,
    REWARDS,
    KillAndRestart,
    walker,
)
from tests.teacher_service.test_service_restart import Serve

LENGTHS = (30, 30, 30, 20)
"""The sub-envs' TimeLimits: some end in the same vector step, some one step apart."""


def walkers_classroom(client: TeacherClient, students: tuple[str, ...], algorithm: str) -> None:
    """Students of one seed: the same reports make them propose the same tasks."""
    client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
    hyper = FAST if algorithm == "alp-gmm" else None
    for student in students:
        client.add_student("walker", student, algorithm, seed=1, hyperparameters=hyper)


def sub_envs(
    make: Callable[[], gym.Env[Any, Any]] | list[Callable[[], gym.Env[Any, Any]]],
    client: TeacherClient,
    classroom_id: str,
    student: str,
    batch: EpisodeBatch | None,
    n: int = len(LENGTHS),
    **kwargs: Any,
) -> list[Callable[[], CurriculumWrapper]]:
    makes = make if isinstance(make, list) else [make] * n

    def one(make: Callable[[], gym.Env[Any, Any]]) -> CurriculumWrapper:
        return CurriculumWrapper(make(), client, classroom_id, student, batch=batch, **kwargs)

    return [lambda make=make: one(make) for make in makes]


def walkers(client: TeacherClient, student: str, batch: EpisodeBatch | None) -> list[Any]:
    makes = [lambda length=length: walker(length) for length in LENGTHS]
    return sub_envs(makes, client, "walker", student, batch)


def run(envs: gym.vector.VectorEnv, steps: int, names: list[str] = NAMES) -> list[dict[str, Any]]:
    """Random actions for ``steps`` vector steps; a record per ended episode, in the order
    they ended (the order of their reports, batched or not)."""
    envs.action_space.seed(0)
    envs.reset(seed=0)
    returns = np.zeros(envs.num_envs)
    ended: list[dict[str, Any]] = []
    for _ in range(steps):
        _, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
        returns += reward  # 0 at a NEXT_STEP autoreset
        for i in np.flatnonzero(terminated | truncated):
            ended.append(
                {
                    "task_id": str(info["task_id"][i]),
                    "task": [float(info["task"][n][i]) for n in names],
                    "return": float(returns[i]),
                    "teacher_episodes": int(info["teacher_episodes"][i]),
                }
            )
            returns[i] = 0.0
    return ended


def check_reported_once(client: TeacherClient, student: str, ended: list[dict[str, Any]]) -> None:
    """The service applied exactly these episodes, once each, with their returns."""
    assert client.get_student("walker", student).episodes == len(ended)
    assert len({r["task_id"] for r in ended}) == len(ended)
    view = client.curriculum("walker", student, recent=len(ended))
    assert view.recent_rewards.tolist() == pytest.approx([r["return"] for r in ended])
    assert view.recent_tasks.tolist() == [r["task"] for r in ended]


def test_a_batch_sends_a_vector_step_s_episodes_in_one_message(tmp_path: Path) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        walkers_classroom(client, ("batched", "one-by-one"), "alp-gmm")
        batch = EpisodeBatch(client, "walker", "batched")
        envs = gym.vector.SyncVectorEnv(walkers(client, "batched", batch))
        ended = run(envs, 400)
        waiting = batch.pending  # ended in the last step: sent by close
        envs.close()
        assert len(ended) >= 50
        assert batch.reported == len(ended) == sum(e.reported for e in envs.envs)  # type: ignore[attr-defined]
        assert batch.messages < len(ended) and batch.largest >= 3
        check_reported_once(client, "batched", ended)
        # Each sub-env holds one task: the one running, or the next of the episode sent at close.
        assert client.get_student("walker", "batched").outstanding_tasks == len(LENGTHS)
        # The last step's info had the count before the batch that carried its episodes.
        assert ended[-1]["teacher_episodes"] <= len(ended) - max(waiting, 1)
        assert batch.teacher_episodes == len(ended)

        # The same run, one report per episode: the same tasks, returns and curriculum.
        envs = gym.vector.SyncVectorEnv(walkers(client, "one-by-one", None))
        alone = run(envs, 400)
        envs.close()
        key = ["task", "return"]
        assert [[r[k] for k in key] for r in alone] == [[r[k] for k in key] for r in ended]
        batched = client.curriculum("walker", "batched").state
        assert batched == client.curriculum("walker", "one-by-one").state
        assert batched.fit_count > 0  # the GMM was refit from the batched reports


def test_same_step_autoreset_sends_batches_of_one(tmp_path: Path) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        walkers_classroom(client, ("s",), "random")
        batch = EpisodeBatch(client.address, "walker", "s")  # a client of its own
        envs = gym.vector.SyncVectorEnv(
            walkers(client, "s", batch), autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
        )
        envs.action_space.seed(0)
        envs.reset(seed=0)
        ended = 0
        for _ in range(100):
            _, _, terminated, truncated, _ = envs.step(envs.action_space.sample())
            ended += int(np.sum(terminated | truncated))
            assert batch.pending == 0  # each sub-env reset (and sent) at once
        envs.close()
        assert ended >= 10 and batch.reported == batch.messages == ended
        assert client.get_student("walker", "s").episodes == ended


def test_a_cut_episode_is_not_sent_and_close_sends_what_waits(tmp_path: Path) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        walkers_classroom(client, ("s",), "random")
        batch = EpisodeBatch(client, "walker", "s")
        a, b = (batch.wrap(walker(max_episode_steps=10)) for _ in range(2))

        def finish(env: CurriculumWrapper) -> tuple[float, dict[str, Any]]:
            episode_return, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, info = env.step(env.action_space.sample())
                episode_return, done = episode_return + float(reward), terminated or truncated
            return episode_return, info

        a.reset(seed=1)
        a_return, a_info = finish(a)
        assert a_info["teacher_episodes"] == 0 and batch.pending == 1  # waiting, not sent
        _, first = b.reset(seed=2)
        for _ in range(4):
            b.step(b.action_space.sample())
        _, again = b.reset()  # cut: the cut task runs again, nothing sent
        assert again["task_id"] == first["task_id"] and b.cut == 1
        assert batch.messages == 0 and client.get_student("walker", "s").episodes == 0
        b_return, _ = finish(b)  # the new episode's return only
        _, a_next = a.reset()  # sends both
        assert batch.messages == 1 and batch.reported == 2 and (a.reported, b.reported) == (1, 1)
        assert a_next["teacher_episodes"] == 2
        _, b_next = b.reset()  # its next task came with the batch
        assert batch.messages == 1 and b_next["teacher_episodes"] == 2
        assert b_next["task_id"] not in (first["task_id"], a_info["task_id"])
        view = client.curriculum("walker", "s")
        assert view.recent_rewards.tolist() == pytest.approx([a_return, b_return])

        a_last, _ = finish(a)
        assert batch.pending == 1
        a.close()  # sends it; the batch stays open for b
        assert batch.messages == 2 and batch.pending == 0
        student = client.get_student("walker", "s")
        assert student.episodes == 3 and student.outstanding_tasks == 2  # a's next, b's
        assert client.curriculum("walker", "s").recent_rewards[-1] == pytest.approx(a_last)
        finish(b)
        b.close()  # the last wrapper out closes the batch, after sending
        assert client.get_student("walker", "s").episodes == 4 and batch.reported == 4


def test_a_self_paced_student_s_value_requests_are_answered_through_a_batch() -> None:
    shapes: list[tuple[int, ...]] = []

    def value_fn(observations: np.ndarray) -> np.ndarray:
        shapes.append(observations.shape)
        return values_case.critic(observations)

    with running_service() as (_, client):
        client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
        for student in ("batched", "one-by-one"):
            client.add_student("walker", student, "self-paced", seed=3, hyperparameters=SP)
        batch = EpisodeBatch(client, "walker", "batched", value_fn=value_fn)
        envs = gym.vector.SyncVectorEnv(
            sub_envs(values_case.ContextEnv, client, "walker", "batched", batch, n=3)
        )
        ended = run(envs, 150)
        envs.close()
        assert shapes and all(s[1:] == (2, 2) for s in shapes)
        assert batch.messages < batch.reported == len(ended)
        state = client.curriculum("walker", "batched").state
        assert state.extra["updates"] == len(shapes) >= 3

        envs = gym.vector.SyncVectorEnv(
            sub_envs(
                values_case.ContextEnv, client, "walker", "one-by-one", None, n=3, value_fn=value_fn
            )
        )
        alone = run(envs, 150)
        envs.close()
        assert [r["task"] for r in alone] == [r["task"] for r in ended]
        assert client.curriculum("walker", "one-by-one").state == state


SP = {"sp_update_frequency": 40, "sp_update_offset": 40, "initial_mean": [0.3, 0.7]}


def test_without_value_fn_a_batch_says_what_to_pass() -> None:
    with running_service() as (_, client):
        client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
        client.add_student("walker", "s", "self-paced", seed=3, hyperparameters=SP)
        batch = EpisodeBatch(client, "walker", "s")
        env = batch.wrap(values_case.ContextEnv())
        env.reset()
        with pytest.raises(CurriculumConfigError, match="value_fn"):
            for _ in range(20):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()
        assert batch.pending == 1  # kept, not dropped: close tries again, and says so
        with pytest.warns(RuntimeWarning, match="1 ended episode.*could not be sent.*value_fn"):
            env.close()  # closes the env all the same: a vector env closes every sub-env
        assert batch.pending == 1 and env.reported == 0


def test_the_env_s_is_success_reaches_the_teacher_through_a_batch() -> None:
    with running_service() as (_, client):
        client.create_classroom(
            "goals",
            success_case.LOW,
            success_case.HIGH,
            names=success_case.NAMES,
            reward_range=success_case.REWARDS,
        )
        for student in ("batched", "one-by-one"):
            hyper = success_case.SETTER
            client.add_student("goals", student, "setter-solver", seed=6, hyperparameters=hyper)
        batch = EpisodeBatch(client, "goals", "batched")
        envs = gym.vector.SyncVectorEnv(
            sub_envs(success_case.GoalEnv, client, "goals", "batched", batch, n=3)
        )
        ended = run(envs, 60, success_case.NAMES)  # 3 steps and a reset: 15 batches of 3
        envs.close()
        assert batch.largest == 3 and batch.reported == len(ended) == 45
        extra = client.curriculum("goals", "batched").state.extra
        assert extra["buffer"] == 5.0
        successes = [success_case.succeeds(np.array(r["task"])) for r in ended[-5:]]
        assert extra["buffer_successes"] == sum(successes)

        envs = gym.vector.SyncVectorEnv(
            sub_envs(success_case.GoalEnv, client, "goals", "one-by-one", None, n=3)
        )
        alone = run(envs, 60, success_case.NAMES)
        envs.close()
        assert [r["task"] for r in alone] == [r["task"] for r in ended]
        assert client.curriculum("goals", "one-by-one").state.extra == extra


def test_kill_9_of_the_service_mid_training_loses_and_doubles_nothing(tmp_path: Path) -> None:
    db = tmp_path / "service.db"
    server = Serve(db)
    address = server.address
    with TeacherClient(address, timeout=30) as client:
        client.wait_ready(30)
        walkers_classroom(client, ("s",), "alp-gmm")
    batch = EpisodeBatch(address, "walker", "s", reconnect_timeout_s=120)
    envs = gym.vector.SyncVectorEnv(walkers(batch.client, "s", batch))
    killer = KillAndRestart(server, db, lambda: batch.reported, lambda: batch.retries)
    killer.start()
    ended = run(envs, 400)
    server = killer.finished()
    envs.close()
    assert batch.retries > 0
    assert len(ended) > 8 + 20  # trained on well after the restart
    assert batch.messages < batch.reported == len(ended)
    with TeacherClient(address, timeout=30) as client:
        check_reported_once(client, "s", ended)
        assert client.get_student("walker", "s").outstanding_tasks == len(LENGTHS)
    code, _ = server.terminate()
    assert code == 0


def test_a_batch_refuses_a_misfit_wrapper_and_another_process(tmp_path: Path) -> None:
    with running_service(db=str(tmp_path / "service.db")) as (_, client):
        walkers_classroom(client, ("s", "t"), "random")
        batch = EpisodeBatch(client, "walker", "s")
        with pytest.raises(CurriculumConfigError, match="one batch, one student"):
            CurriculumWrapper(walker(), client, "walker", "t", batch=batch)
        with TeacherClient("127.0.0.1:1") as other:
            with pytest.raises(CurriculumConfigError, match=r"batch\.client"):
                CurriculumWrapper(walker(), other, "walker", "s", batch=batch)
        with pytest.raises(CurriculumConfigError, match="prefetch=False"):
            CurriculumWrapper(walker(), client.address, "walker", "s", prefetch=False, batch=batch)
        for copies in (pickle.dumps, copy.deepcopy):
            with pytest.raises(CurriculumConfigError, match=r"cannot be pickled.*SyncVectorEnv"):
                copies(batch)
        # AsyncVectorEnv pickles its env functions for its sub-processes (spawn): refused
        # in the parent, before any sub-process starts.
        fns = sub_envs(walker, client, "walker", "s", batch, n=2)
        with pytest.raises(CurriculumConfigError, match="AsyncVectorEnv"):
            gym.vector.AsyncVectorEnv(fns, context="spawn")
        # A batch inherited by a forked process (its pid is not this one's) refuses use.
        env = batch.wrap(walker())
        env.reset(seed=0)
        batch.pid = -1
        with pytest.raises(CurriculumConfigError, match="used in process"):
            batch.wrap(walker())
        with pytest.raises(CurriculumConfigError, match="SyncVectorEnv"):
            while True:
                env.step(env.action_space.sample())
        batch.pid = client.pid
        env.close()


def test_a_refused_episode_does_not_hold_up_the_others(tmp_path: Path) -> None:
    """One sub-env's task expires (another client of the student took its slot): its
    episode is refused and dropped, the other sub-env's goes through, and the next sends
    are not blocked by it."""
    from teacher_service.errors import FailedPreconditionError
    from teacher_service.registry import Limits

    limits = Limits(max_outstanding_tasks=3)
    with running_service(str(tmp_path / "t.db"), limits=limits) as (_, client):
        client.create_classroom("walker", LOW, HIGH, names=NAMES, reward_range=REWARDS)
        client.add_student("walker", "s", "random", seed=1)
        batch = EpisodeBatch(client, "walker", "s")
        a, b = batch.wrap(walker(max_episode_steps=5)), batch.wrap(walker(max_episode_steps=5))
        a.reset(seed=1)
        b.reset(seed=2)
        client.sample_task("walker", "s")  # 3 outstanding: a's, b's, this one
        client.sample_task("walker", "s")  # a 4th: the oldest (a's) expires
        for env in (a, b):
            ended = False
            while not ended:
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                ended = terminated or truncated
        assert batch.pending == 2
        with pytest.raises(FailedPreconditionError, match="expired"):
            a.reset()
        assert batch.pending == 0 and batch.reported == 1
        assert (a.reported, b.reported) == (0, 1)
        assert client.get_student("walker", "s").episodes == 1
        b.reset()  # its next task came with the batch: no send
        a.reset()  # a new task, sampled: it runs again
        assert a.task is not None and b.task is not None
        a.close()
        b.close()
