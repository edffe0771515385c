"""``CurriculumWrapper``: any Gymnasium env, trained by any RL library, on a teacher's curriculum.

    import gymnasium as gym
    import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)
    from student_worker.wrappers import CurriculumWrapper

    env = CurriculumWrapper(gym.make("StumpTracks-v0"), "127.0.0.1:50051", "walker", "s0")
    model = stable_baselines3.SAC("MlpPolicy", env).learn(100_000)

What it does, episode by episode:

* ``reset`` asks the teacher service for the student's next task (SampleTask) and passes it
  to the env as ``reset(options={name: value})`` with the classroom's dimension names, or
  as ``apply_task(env, values)`` returns it (``values`` maps names to floats; return the
  options to pass, or None when ``apply_task`` set the task itself).
* ``step`` adds up the episode's return; on the step that ends the episode (``terminated``
  or ``truncated``) it reports that return for the task id (ReportEpisode), once. With
  ``prefetch`` (the default) the same call brings the next task, so an episode costs one
  round trip; that task then stays outstanding on the server if the env is closed before
  another reset (``prefetch=False``: two round trips, none left outstanding).
* ``info`` (of ``reset`` and of every ``step``) holds ``task`` (``{name: value}``),
  ``task_id`` and ``teacher_episodes``, the student's applied episodes as the teacher
  last said (after this episode's report, on its last step; with a ``batch``, after the
  last batch sent: see below).
* A teacher that learns from the student's value estimates (``self-paced``) needs each
  episode's steps (always reported) and initial observation, and, at its update points,
  the values of recent initial observations under the current policy: pass ``value_fn``
  (``value_fn(observations) -> values``; the wrapper then reports the observation that
  ``reset`` returned, and calls ``value_fn`` when the service asks, inside the ``step``
  that reports, before the next task comes). For SB3, e.g. SAC:
  ``value_fn=lambda obs: sac_values(model, obs)`` (``examples/sb3_stump_tracks.py``).
* A teacher that learns from a binary success (``goal-gan``, ``setter-solver``) gets the
  env's ``info["is_success"]`` of the episode's last step with its report, where the env
  sets one; else it decides from the return (its ``success_threshold``).

An episode cut short by a ``reset`` before it ended (a trainer restarting its loop) is not
reported: the teacher never sees a partial return, and the cut task is run again from the
start by the new episode, so the teacher still gets exactly one report for it. An episode
is therefore reported exactly once or, if the program stops in its middle, not at all (its
task stays outstanding on the server).

A teacher restart is ridden out: every call is retried with the same idempotency key (the
SampleTask ``request_id``, the report's task id) until ``reconnect_timeout_s``, and the
server applies a report once and answers a repeated SampleTask with the task it issued
the first time. Nothing is lost and nothing counted twice.

In a vector env each sub-env is a wrapper with a connection of its own; give it the
address (or a :class:`~teacher_service.client.sync.TeacherClient`: one made in another process
is reopened from its configuration). With ``AsyncVectorEnv`` use ``context="spawn"`` (or
``"forkserver"``) when the parent process has used gRPC: a process forked from one with
running gRPC threads is not safe. Sub-envs may share one student (each holds its own
outstanding task) or have one each.

Sub-envs of a ``SyncVectorEnv`` that share one student can share an
:class:`~student_worker.episode_batch.EpisodeBatch` (``batch=``, or ``batch.wrap(env)``):
the step that ends an episode then hands it to the batch instead of reporting it, and the
next ``reset`` of a sub-env whose episode waits sends every waiting episode as one
``EpisodeResults`` message on the student's RunEpisodes stream, which brings the next task
of each. With the default (NEXT_STEP) autoreset that is one message per vector step,
whatever the number of sub-envs that ended in it; the service applies it exactly as the
same reports one by one. Everything above holds with a batch, with these differences: the
report leaves at the next reset (value requests are answered there), or at ``close``
(which sends what waits: close the vector env); ``teacher_episodes`` on an episode's last
step is the count before its batch, and updates at the reset that sends it; the first
task of each sub-env still comes from SampleTask. A batch belongs to one process and
refuses to be pickled or used in another (``AsyncVectorEnv``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any, Protocol, SupportsFloat

import gymnasium as gym
import numpy as np

from teacher_service.client import TeacherClient, ValuesNeededError, calls
from teacher_service.client.retry import Backoff, retry
from teacher_service.errors import NotFoundError
from teacher_service.models import IssuedTask

__all__ = ["ApplyTask", "CurriculumConfigError", "CurriculumWrapper", "EpisodeSender"]

ApplyTask = Callable[[gym.Env[Any, Any], dict[str, float]], Mapping[str, Any] | None]
"""``apply_task(env, values) -> options``: how a task reaches the env."""


class CurriculumConfigError(ValueError):
    """The wrapper cannot work as configured (the message says what to change)."""


def reconnect_backoff(deadline_s: float) -> Backoff:
    """The back-off of calls retried while the service is away, up to ``deadline_s``;
    jittered, so that the sub-envs of a vector env that lost the server retry apart."""
    return Backoff(initial_s=0.1, max_s=2.0, attempts=None, deadline_s=deadline_s, jitter=0.5)


@contextmanager
def values_named(where: str, has_value_fn: bool) -> Iterator[None]:
    """Report errors that mean "pass ``value_fn=``" as a :class:`CurriculumConfigError`
    that says so (the student's teacher learns from value estimates)."""
    try:
        yield
    except ValuesNeededError as error:
        raise CurriculumConfigError(f"{where}: pass value_fn=: {error}") from None
    except ValueError as error:
        if not has_value_fn and "initial observation" in str(error):
            raise CurriculumConfigError(
                f"{where}: the student's teacher learns from value estimates "
                f"({error}): pass value_fn="
            ) from None
        raise


class EpisodeSender(Protocol):
    """What a wrapper with ``batch=`` asks of its batch
    (:class:`student_worker.episode_batch.EpisodeBatch`, which depends on this module, not
    the other way round)."""

    client: TeacherClient
    value_fn: Callable[[Any], Any] | None

    def _check_member(self, wrapper: CurriculumWrapper, client: TeacherClient | str) -> None: ...

    def _join(self, wrapper: CurriculumWrapper) -> None: ...

    def _add(
        self,
        wrapper: CurriculumWrapper,
        task_id: str,
        reward: float,
        steps: int,
        initial_observation: np.ndarray | None,
        success: bool | None,
    ) -> None: ...

    def send(self) -> int: ...

    def _leave(self, wrapper: CurriculumWrapper) -> None: ...


class CurriculumWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Make ``env`` curriculum-driven by one student of a teacher service (module docstring).

    Args:
        env: any Gymnasium env whose ``reset(options=...)`` takes the task (or see
            ``apply_task``).
        client: the service's ``host:port``, or a :class:`TeacherClient`.
        classroom_id: the classroom; its dimension names are the option names.
        student_id: the student, added to the classroom beforehand (``add_student``).
        apply_task: ``apply_task(env, values) -> options`` instead of the default
            ``options = values``.
        reconnect_timeout_s: how long a call keeps retrying while the service is away.
        prefetch: get the next task with each report (one round trip per episode).
        value_fn: the student's value estimates, for a teacher that asks for them
            (Self-Paced): ``value_fn(observations)`` gets the requested initial
            observations, one per row (an array ``(n, *observation_space.shape)`` for a
            ``Box`` space, a list of observations for another space), and returns ``n``
            numbers, the current policy's values of them (a critic's ``V(s)``, or
            ``Q(s, pi(s))``).
        batch: an :class:`~student_worker.episode_batch.EpisodeBatch` of the same student
            that the sub-envs of a ``SyncVectorEnv`` share: the episodes that end in one
            vector step go to the service as one message, sent at the next ``reset`` of
            one of them (``client`` then names the batch's service: its client, its
            address or a client of its configuration; the wrapper calls through the
            batch's client; its ``value_fn`` defaults to the batch's; ``prefetch`` must
            stay True).
            ``batch.wrap(env)`` makes such a wrapper.

    Raises:
        CurriculumConfigError: an unknown classroom or student, or dimension names the env
            says it does not take (an env with a ``task_option_keys`` attribute, like
            ``StumpTracks``); a task the env refuses raises it from ``reset``.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        client: TeacherClient | str,
        classroom_id: str,
        student_id: str,
        apply_task: ApplyTask | None = None,
        reconnect_timeout_s: float = 120.0,
        prefetch: bool = True,
        value_fn: Callable[[Any], Any] | None = None,
        batch: EpisodeSender | None = None,
    ) -> None:
        super().__init__(env)
        self.batch = batch
        """The batch this wrapper's episodes are sent with (None: one report each)."""
        self._unsent = False  # the last episode ended and waits in the batch
        if batch is not None:
            value_fn = batch.value_fn if value_fn is None else value_fn
        self.value_fn = value_fn
        self._initial_observation: np.ndarray | None = None
        self.classroom_id = classroom_id
        self.student_id = student_id
        self.apply_task = apply_task
        self.prefetch = prefetch
        self._next: IssuedTask | None = None  # issued with the last report (prefetch)
        if batch is not None:
            # The batch's calls and the wrapper's go through the batch's client.
            batch._check_member(self, client)
            self.client, self._owns_client = batch.client, False
            if not prefetch:
                raise CurriculumConfigError(
                    f"{self._where()}: prefetch=False with batch=: a batch always brings "
                    "each episode's next task"
                )
        elif isinstance(client, TeacherClient):
            self._owns_client = client.pid != os.getpid()
            # A client made in the parent of a forked sub-env: its channel is unusable here.
            self.client = client if client.pid == os.getpid() else client.from_config(client.config)
        else:
            self._owns_client = True
            self.client = TeacherClient(client)
        self.backoff = reconnect_backoff(reconnect_timeout_s)
        self.retries = 0
        """Calls retried because the service was away (past the channel's own retries)."""
        self.names = self._check_configuration()
        self.task: IssuedTask | None = None
        """The task of the current episode (None before the first reset)."""
        self.teacher_episodes = self._retrying(
            lambda: self.client.get_student(classroom_id, student_id)
        ).episodes
        self.episode_return = 0.0
        self.episode_steps = 0
        self.reported = 0
        """Episodes this wrapper reported."""
        self.cut = 0
        """Episodes cut by a reset before they ended (not reported; their task rerun)."""
        self._ended = True  # no episode running: a reset starts one with a new task
        self._values: dict[str, float] = {}
        if batch is not None:
            batch._join(self)

    # -- set-up ----------------------------------------------------------------------

    def _retrying(self, call: Callable[[], Any]) -> Any:
        return retry(call, self.backoff, on_retry=self._count_retry)

    def _count_retry(self, error: BaseException, sleep_s: float) -> None:
        self.retries += 1

    def _where(self) -> str:
        return (
            f"CurriculumWrapper(classroom {self.classroom_id!r}, student {self.student_id!r} "
            f"on {self.client.address})"
        )

    def _check_configuration(self) -> tuple[str, ...]:
        try:
            classroom = self._retrying(lambda: self.client.get_classroom(self.classroom_id))
        except NotFoundError as error:
            raise CurriculumConfigError(f"{self._where()}: {error}") from None
        students = [s.student_id for s in classroom.students]
        if self.student_id not in students:
            raise CurriculumConfigError(
                f"{self._where()}: classroom {self.classroom_id!r} has no student "
                f"{self.student_id!r} (it has {students}); add it with client.add_student"
            )
        names = tuple(classroom.spec.names)
        accepted = getattr(self.env.unwrapped, "task_option_keys", None)
        if self.apply_task is None and accepted is not None:
            unknown = [n for n in names if n not in accepted]
            if unknown:
                raise CurriculumConfigError(
                    f"{self._where()}: the env {type(self.env.unwrapped).__name__} takes the "
                    f"reset options {list(accepted)}, not the classroom's dimension(s) "
                    f"{unknown}; rename the classroom's dimensions or pass apply_task"
                )
        return names

    # -- the episode loop ------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if not self._ended:
            self.cut += 1  # keep self.task: the cut task runs again, from the start
        else:
            if self._unsent:
                assert self.batch is not None
                self.batch.send()  # every waiting episode, this one's too: its next task
            if self._next is not None:
                self.task, self._next = self._next, None
            else:
                request_id = calls.new_request_id()  # the same on every retry: one task
                self.task = self._retrying(
                    lambda: self.client.sample_task(self.classroom_id, self.student_id, request_id)
                )
        assert self.task is not None
        values = self._values = self.task_values()
        task_options = self._task_options(values)
        clash = sorted(set(options or {}) & set(task_options))
        if clash:
            raise CurriculumConfigError(
                f"{self._where()}: reset(options=...) sets {clash}, which the curriculum sets"
            )
        try:
            obs, info = self.env.reset(seed=seed, options={**(options or {}), **task_options})
        except ValueError as error:
            raise CurriculumConfigError(
                f"{self._where()}: the env refused task {self.task.task_id} {values} "
                f"(as reset options {task_options}): {error}"
            ) from error
        self.episode_return, self.episode_steps, self._ended = 0.0, 0, False
        if self.value_fn is not None:
            self._initial_observation = _flat(self.observation_space, obs)
        return obs, self._add_info(dict(info))

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._ended:
            # Stepping past the end (undefined in Gymnasium): pass through, report nothing.
            return obs, reward, terminated, truncated, info
        self.episode_return += float(reward)
        self.episode_steps += 1
        if terminated or truncated:
            if self.batch is None:
                self._report(_success_of(info))
            else:
                self._hand_over(_success_of(info))
        return obs, reward, terminated, truncated, self._add_info(info)

    def _hand_over(self, success: bool | None) -> None:
        """The batch keeps the ended episode; the next reset (or close) sends it."""
        assert self.batch is not None and self.task is not None
        self.batch._add(
            self,
            self.task.task_id,
            self.episode_return,
            self.episode_steps,
            self._initial_observation,
            success,
        )
        self._ended = self._unsent = True

    def _sent(self, next_task: IssuedTask | None, teacher_episodes: int | None) -> None:
        """The batch sent this wrapper's episode: ``next_task`` is its next task (None:
        the service refused the episode; the next reset samples a task)."""
        self._next, self._unsent = next_task, False
        if teacher_episodes is not None:
            self.teacher_episodes = teacher_episodes
        self.reported += next_task is not None

    def _report(self, success: bool | None = None) -> None:
        task = self.task
        assert task is not None
        episode_return = self.episode_return
        value_fn = None if self.value_fn is None else self._value_estimates
        with values_named(self._where(), self.value_fn is not None):
            ack = self._retrying(
                lambda: self.client.report_episode(
                    self.classroom_id,
                    self.student_id,
                    task.task_id,
                    episode_return,
                    next_task=self.prefetch,
                    steps=self.episode_steps,
                    initial_observation=self._initial_observation,
                    value_fn=value_fn,
                    success=success,
                )
            )
        # A duplicate can only be this wrapper's own retry after a lost answer: the server
        # answers it with the next task it issued the first time.
        self._next = ack.next
        self.teacher_episodes = ack.episodes
        self.reported += 1
        self._ended = True

    def _value_estimates(self, observations: np.ndarray) -> Any:
        """``value_fn`` of requested observations, in the observation space's shape."""
        assert self.value_fn is not None
        space = self.observation_space
        if isinstance(space, gym.spaces.Box):
            return self.value_fn(observations.reshape(len(observations), *space.shape))
        try:
            return self.value_fn([gym.spaces.unflatten(space, row) for row in observations])
        except NotImplementedError:  # a space gymnasium cannot unflatten: the flat rows
            return self.value_fn(observations)

    def task_values(self) -> dict[str, float]:
        """The current task as ``{dimension name: value}``."""
        assert self.task is not None
        return {name: float(v) for name, v in zip(self.names, self.task.values, strict=True)}

    def _task_options(self, values: dict[str, float]) -> dict[str, Any]:
        if self.apply_task is None:
            return dict(values)
        options = self.apply_task(self.env, dict(values))
        return dict(options or {})

    def _add_info(self, info: dict[str, Any]) -> dict[str, Any]:
        info["task"] = dict(self._values)  # a copy: a trainer may keep or change infos
        info["task_id"] = self.task.task_id if self.task is not None else ""
        info["teacher_episodes"] = self.teacher_episodes
        return info

    def close(self) -> None:
        """Close the env (and the client the wrapper made); with a batch, first send what
        waits in it (the last of its wrappers to close closes it)."""
        try:
            if self.batch is not None:
                self.batch._leave(self)  # warns, not raises, when it cannot send
        finally:
            super().close()
            if self._owns_client:
                self.client.close()


def _success_of(info: Mapping[str, Any]) -> bool | None:
    """The episode's success as the env says it on its last step: ``info["is_success"]``
    (the key of Gymnasium-Robotics' goal envs and of SB3's monitor); None where absent."""
    flag = info.get("is_success")
    return None if flag is None else bool(flag)


def _flat(space: gym.Space[Any], observation: Any) -> np.ndarray:
    """``observation`` as one vector of floats (what a report sends)."""
    try:
        flat = gym.spaces.flatten(space, observation)
    except NotImplementedError:  # a space gymnasium cannot flatten
        flat = observation
    return np.asarray(flat, dtype=np.float64).ravel()
