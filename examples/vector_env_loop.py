"""A CleanRL-style training loop over a vector env of curriculum-driven walkers.

    classroom serve --db classroom.db &
    python examples/vector_env_loop.py --num-envs 4 --steps 200000            # one student
    python examples/vector_env_loop.py --num-envs 4 --student-each --async     # 4 processes
    python examples/vector_env_loop.py --num-envs 8 --batch      # one message per vector step

Each sub-env is a ``CurriculumWrapper`` holding its own connection (with ``--async``, in its
own process). By default they share one student, which then has one task outstanding per
sub-env; ``--student-each`` gives every sub-env a student of its own. A thread watches the
first student's curriculum and prints each refit as the server pushes it. ``--batch``
(one shared student, ``SyncVectorEnv``): the sub-envs share an ``EpisodeBatch``, which sends
the episodes that end in the same vector step as one message.

The agent here acts at random, to keep the loop plain: the two lines marked ``agent``
are where CleanRL's SAC or PPO would act and learn. The loop itself is the real one
(autoreset, episode ends read from ``terminations | truncations``, tasks from ``infos``).
"""

from __future__ import annotations

import argparse
import functools
import json
import threading
import time
from pathlib import Path
from typing import Any


def make_env(address: str, classroom_id: str, student_id: str, max_episode_steps: int) -> Any:
    """One sub-env; runs in the sub-process with ``--async`` (spawned: nothing inherited)."""
    from teacher_service.threads import limit_threads

    limit_threads(1, include_torch=False)  # the walker is numpy and Box2D, no torch

    import gymnasium as gym

    import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
    from student_worker.wrappers import CurriculumWrapper

    env = gym.make("StumpTracks-v0", max_episode_steps=max_episode_steps)
    return CurriculumWrapper(env, address, classroom_id, student_id)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--address", default="127.0.0.1:50051")
    parser.add_argument("--classroom", default="stump-tracks")
    parser.add_argument("--student", default="vector")
    parser.add_argument("--algorithm", default="alp-gmm")
    parser.add_argument("--fit-rate", type=int, default=250, help="ALP-GMM episodes per fit")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200_000, help="environment steps, all envs")
    parser.add_argument("--max-episode-steps", type=int, default=2000)
    parser.add_argument("--async", dest="use_async", action="store_true")
    parser.add_argument("--student-each", action="store_true")
    parser.add_argument(
        "--batch", action="store_true", help="send the episodes of one step as one message"
    )
    parser.add_argument("--json", help="write the episode counts and curriculum versions here")
    args = parser.parse_args(argv)

    from teacher_service.threads import limit_threads

    limit_threads(1)

    import gymnasium as gym
    import numpy as np
    from _common import connect, ensure_student  # beside this script
    from watch_curriculum import describe

    client = connect(args.address)
    students = (
        [f"{args.student}-{i}" for i in range(args.num_envs)]
        if args.student_each
        else [args.student]
    )
    hyper = {"fit_rate": args.fit_rate} if args.algorithm == "alp-gmm" else None
    for i, student in enumerate(students):
        ensure_student(client, args.classroom, student, args.algorithm, args.seed + i, hyper)
    start = {s: client.get_student(args.classroom, s).episodes for s in students}

    versions: list[int] = []

    def watch() -> None:
        # Until the main thread closes the client (which ends the stream).
        try:
            for view in client.watch_curriculum(args.classroom, students[0]):
                versions.append(view.version)
                print(f"[curriculum] {describe(view)}", flush=True)
        except Exception:
            pass

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()

    if args.batch and (args.use_async or args.student_each):
        parser.error(
            "--batch needs one shared student in one process (not --async, --student-each)"
        )
    batch = None
    if args.batch:
        import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
        from student_worker.episode_batch import EpisodeBatch

        batch = EpisodeBatch(client, args.classroom, students[0])

        def batched_env(batch: EpisodeBatch = batch) -> Any:
            env = gym.make("StumpTracks-v0", max_episode_steps=args.max_episode_steps)
            return batch.wrap(env)

        fns = [batched_env] * args.num_envs
    else:
        fns = [
            functools.partial(
                make_env,
                args.address,
                args.classroom,
                students[i % len(students)],
                args.max_episode_steps,
            )
            for i in range(args.num_envs)
        ]
    # spawn: forking a process whose gRPC threads are running is unsafe.
    envs = (
        gym.vector.AsyncVectorEnv(fns, context="spawn")
        if args.use_async
        else gym.vector.SyncVectorEnv(fns)
    )
    envs.action_space.seed(args.seed)

    def actor(obs: np.ndarray) -> np.ndarray:
        return envs.action_space.sample()  # agent: your policy, from obs

    obs, _ = envs.reset(seed=args.seed)
    episodes = 0
    returns = np.zeros(args.num_envs)
    for global_step in range(0, args.steps, args.num_envs):
        actions = actor(obs)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        # agent: buffer.add(obs, next_obs, actions, rewards, terminations); then update
        returns += rewards  # the autoreset step after an end brings reward 0
        for i in np.flatnonzero(terminations | truncations):
            episodes += 1
            task = {k: round(float(v[i]), 2) for k, v in infos["task"].items() if k[0] != "_"}
            print(
                f"global_step={global_step} env={i} episodic_return={returns[i]:.1f} "
                f"task={task} teacher_episodes={infos['teacher_episodes'][i]}",
                flush=True,
            )
            returns[i] = 0.0
        obs = next_obs
    envs.close()
    taught = sum(client.get_student(args.classroom, s).episodes - start[s] for s in students)
    print(f"the loop ended {episodes} episodes; the teacher applied {taught}")
    # Let the watcher print the last change before the client closes (its stream with it).
    final = client.curriculum(args.classroom, students[0], recent=0).version
    deadline = time.monotonic() + 30
    while (not versions or versions[-1] < final) and time.monotonic() < deadline:
        time.sleep(0.05)
    counts = {"loop_episodes": episodes, "teacher_episodes": taught, "versions": versions}
    if batch is not None:
        counts["messages"] = batch.messages
        print(f"{batch.reported} episodes in {batch.messages} messages (at most {batch.largest})")
    client.close()
    watcher.join(10)
    if args.json:
        Path(args.json).write_text(json.dumps(counts))
    return counts


if __name__ == "__main__":
    main()
