"""``EpisodeBatch``: the sub-envs of a vector env report the episodes that end together in
one message.

    import gymnasium as gym
    from student_worker.episode_batch import EpisodeBatch

    batch = EpisodeBatch("127.0.0.1:50051", "walker", "s0")
    envs = gym.vector.SyncVectorEnv([lambda: batch.wrap(gym.make("StumpTracks-v0"))] * 8)
    ...  # train on envs
    envs.close()  # sends the episodes still waiting (closing the last sub-env closes the batch)

Each sub-env is a :class:`~student_worker.wrappers.CurriculumWrapper` of the batch's student
(``batch.wrap(env)``, or ``CurriculumWrapper(env, batch.client, classroom, student,
batch=batch)``). On the step that ends its episode a sub-env hands the episode (its task id,
return, steps, initial observation with a ``value_fn``, ``info["is_success"]``) to the batch
instead of reporting it; at its next ``reset``, if that episode is still waiting, the batch
sends every waiting episode in one ``EpisodeResults`` message (the student's RunEpisodes
stream, :meth:`~teacher_service.client.sync.EpisodeStream.report_many`) and gives each
waiting sub-env its next task. ``SyncVectorEnv``'s default autoreset (NEXT_STEP) resets the
sub-envs that ended at the *next* step, so every sub-env that ended in one vector step has
ended before the first of them resets: one message a vector step, however many episodes
ended in it. The service applies the batch exactly as the same reports one by one, in
order (the order the episodes ended), in one durable step and at a fraction of the CPU per
report. With SAME_STEP autoreset (or SB3's ``DummyVecEnv``), which resets a sub-env at
once, it works the same with batches of one.

What the plain wrapper guarantees holds: each ended episode is reported exactly once with
its own return (an episode waits in the batch until a reset or ``close`` sends it), a cut
episode is not reported and its task runs again, a teacher restart is ridden out (the
batch retries ``report_many``, which is safe to repeat, with the wrapper's back-off until
``reconnect_timeout_s``: applied episodes come back as duplicates with the same next
tasks), and the service's value requests are answered inside the ``reset`` that sends,
by the sub-envs' ``value_fn``. ``info["teacher_episodes"]`` is the student's count after
the last batch sent: on an episode's last step it does not include that episode yet; the
``reset`` that sends the batch (and each step after it) shows the count after it. Each
sub-env's first task comes from SampleTask (with a request id, retried), as the plain
wrapper's.

``close()`` of a sub-env (``envs.close()`` closes them all) sends what is waiting; those
episodes' next tasks then stay outstanding on the server, as the plain wrapper's
prefetched ones. A batch is one process's: its sub-envs must share that process
(``SyncVectorEnv``). It refuses to be pickled or copied (``AsyncVectorEnv`` with
``spawn`` or ``forkserver`` pickles its env functions, so it fails at once, naming the
problem), and a batch inherited by a forked process refuses to be used there (the
sub-process's wrapper raises). In an ``AsyncVectorEnv`` give each sub-env its own
connection instead (no batch).

Counters: :attr:`EpisodeBatch.messages` (batches sent), :attr:`EpisodeBatch.reported`
(episodes in them), :attr:`EpisodeBatch.largest` (the most episodes in one),
:attr:`EpisodeBatch.retries`.
"""

from __future__ import annotations

import os
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np

from student_worker.wrappers import (
    ApplyTask,
    CurriculumConfigError,
    CurriculumWrapper,
    reconnect_backoff,
    values_named,
)
from teacher_service.client import EpisodeStream, TeacherClient
from teacher_service.client.retry import retry
from teacher_service.errors import FailedPreconditionError, NotFoundError
from teacher_service.models import IssuedTask

__all__ = ["EpisodeBatch"]


@dataclass(frozen=True)
class _Ended:
    """An episode that ended and waits to be sent."""

    wrapper: CurriculumWrapper
    task_id: str
    reward: float
    steps: int
    initial_observation: np.ndarray | None
    success: bool | None


class EpisodeBatch:
    """The episodes of one student's sub-envs, sent together (module docstring).

    Args:
        client: the service's ``host:port``, or a :class:`TeacherClient` (of this process);
            the sub-envs make their calls through it too.
        classroom_id: the classroom.
        student_id: the student the sub-envs share.
        value_fn: the default ``value_fn`` of the batch's wrappers (a self-paced teacher).
        reconnect_timeout_s: how long a send keeps retrying while the service is away.
        stream_timeout: the RunEpisodes stream's deadline (it reopens after it).
    """

    def __init__(
        self,
        client: TeacherClient | str,
        classroom_id: str,
        student_id: str,
        value_fn: Callable[[Any], Any] | None = None,
        reconnect_timeout_s: float = 120.0,
        stream_timeout: float = 3600.0,
    ) -> None:
        self.pid = os.getpid()
        """The process the batch belongs to."""
        if isinstance(client, TeacherClient) and client.pid == os.getpid():
            self.client, self._owns_client = client, False
        elif isinstance(client, TeacherClient):
            self.client, self._owns_client = TeacherClient.from_config(client.config), True
        else:
            self.client, self._owns_client = TeacherClient(client), True
        self.classroom_id = classroom_id
        self.student_id = student_id
        self.value_fn = value_fn
        self.stream_timeout = stream_timeout
        self.reconnect_timeout_s = reconnect_timeout_s
        self.backoff = reconnect_backoff(reconnect_timeout_s)
        self.messages = 0
        """Batches sent: one ``EpisodeResults`` message each (a value request's answer or
        a reconnect sends it, or its rest, again: not counted)."""
        self.reported = 0
        """Episodes sent (and acknowledged by the service)."""
        self.largest = 0
        """The most episodes sent in one message."""
        self.retries = 0
        """Sends retried because the service was away (past the stream's own retries)."""
        self.teacher_episodes: int | None = None
        """The student's applied episodes after the last batch (None before the first)."""
        self._pending: list[_Ended] = []
        self._members: list[CurriculumWrapper] = []
        self._stream: EpisodeStream | None = None
        self._lock = threading.Lock()

    def __reduce__(self) -> NoReturn:
        raise CurriculumConfigError(
            f"{self._where()} cannot be pickled or copied: its sub-envs must share one "
            "process (gym.vector.SyncVectorEnv); in an AsyncVectorEnv give each sub-env "
            "its own connection (a CurriculumWrapper without batch=)"
        )

    def _where(self) -> str:
        return (
            f"EpisodeBatch(classroom {self.classroom_id!r}, student {self.student_id!r} "
            f"on {self.client.address})"
        )

    def _check_process(self) -> None:
        if os.getpid() != self.pid:
            raise CurriculumConfigError(
                f"{self._where()} was made in process {self.pid} and is used in process "
                f"{os.getpid()} (a forked AsyncVectorEnv?): its sub-envs must share its "
                "process (gym.vector.SyncVectorEnv); in an AsyncVectorEnv give each sub-env "
                "its own connection (a CurriculumWrapper without batch=)"
            )

    # -- the wrappers ----------------------------------------------------------------

    def wrap(
        self,
        env: gym.Env[Any, Any],
        apply_task: ApplyTask | None = None,
        value_fn: Callable[[Any], Any] | None = None,
    ) -> CurriculumWrapper:
        """``env`` as a sub-env of this batch: a :class:`CurriculumWrapper` of its student."""
        return CurriculumWrapper(
            env,
            self.client,
            self.classroom_id,
            self.student_id,
            apply_task=apply_task,
            reconnect_timeout_s=self.reconnect_timeout_s,
            value_fn=value_fn,
            batch=self,
        )

    @property
    def pending(self) -> int:
        """Episodes that ended and wait to be sent."""
        return len(self._pending)

    def _check_member(self, wrapper: CurriculumWrapper, client: TeacherClient | str) -> None:
        """Whether ``wrapper`` (its constructor's arguments) may join the batch."""
        self._check_process()
        if (wrapper.classroom_id, wrapper.student_id) != (self.classroom_id, self.student_id):
            raise CurriculumConfigError(
                f"{self._where()}: a wrapper of classroom {wrapper.classroom_id!r}, student "
                f"{wrapper.student_id!r} cannot join it (one batch, one student)"
            )
        same = (
            client == self.client.address
            if isinstance(client, str)
            else client is self.client or client.config == self.client.config
        )
        if not same:
            shown = client if isinstance(client, str) else f"a TeacherClient of {client.address}"
            raise CurriculumConfigError(
                f"{self._where()}: the wrapper was given {shown}; with batch= pass the "
                "batch's client (batch.client), its address or a client of the same "
                "configuration, or use batch.wrap(env)"
            )

    def _join(self, wrapper: CurriculumWrapper) -> None:
        """``wrapper`` is one of the batch's sub-envs (until it closes)."""
        with self._lock:
            if wrapper not in self._members:
                self._members.append(wrapper)

    def _add(
        self,
        wrapper: CurriculumWrapper,
        task_id: str,
        reward: float,
        steps: int,
        initial_observation: np.ndarray | None,
        success: bool | None,
    ) -> None:
        """Keep ``wrapper``'s ended episode until the next send."""
        self._check_process()
        with self._lock:
            self._pending.append(
                _Ended(wrapper, task_id, reward, steps, initial_observation, success)
            )

    def _leave(self, wrapper: CurriculumWrapper) -> None:
        """``wrapper`` closes: send what waits; the last one out closes the batch. A send
        that fails (the service away past ``reconnect_timeout_s``) is a warning here, not
        an error, so that a vector env's ``close`` closes every sub-env; the episodes it
        could not send stay pending (``batch.send()`` tries again)."""
        try:
            self.send()
        except Exception as error:
            warnings.warn(
                f"{self._where()}: {self.pending} ended episode(s) could not be sent at "
                f"close ({error}); batch.send() tries again",
                RuntimeWarning,
                stacklevel=3,
            )
        finally:
            with self._lock:
                if wrapper in self._members:
                    self._members.remove(wrapper)
                last = not self._members
            if last:
                self._close_connection()

    # -- sending -----------------------------------------------------------------------

    def _stream_here(self) -> EpisodeStream:
        if self._stream is None:
            self._stream = self.client.episodes(
                self.classroom_id, self.student_id, stream_timeout=self.stream_timeout
            )
        return self._stream

    def _count_retry(self, error: BaseException, sleep_s: float) -> None:
        self.retries += 1

    def send(self) -> int:
        """Send every waiting episode in one message and give each waiting sub-env its next
        task; the number sent (0 when none waited). A sub-env's ``reset`` calls it when
        its own episode waits; call it yourself to send earlier.

        An episode the service refuses (its task expired, say, when another client of the
        student holds many tasks) does not hold up the others: the batch is sent again one
        episode a message (those already applied come back as duplicates with their next
        tasks), the refused one is dropped (its sub-env samples a new task at its reset,
        as after a cut) and the first refusal is raised once the others are delivered."""
        self._check_process()
        with self._lock:
            batch = list(self._pending)
            if not batch:
                return 0
            stream = self._stream_here()
            # The service asks for values of observations that the sub-envs reported: any
            # of them (one observation space) turns the rows into the space's shape.
            stream.value_fn = next(
                (e.wrapper._value_estimates for e in batch if e.wrapper.value_fn is not None),
                None,
            )
            refused: Exception | None = None
            with values_named(self._where(), stream.value_fn is not None):
                try:
                    tasks: list[IssuedTask | None] = list(self._report(stream, batch))
                except (NotFoundError, FailedPreconditionError):
                    tasks, refused = self._one_by_one(stream, batch)
            last = stream.last
            episodes = None if last is None else int(last.episodes)
            del self._pending[: len(batch)]
            self.messages += 1
            self.reported += sum(task is not None for task in tasks)
            self.largest = max(self.largest, len(batch))
            self.teacher_episodes = episodes
        for entry, task in zip(batch, tasks, strict=True):
            entry.wrapper._sent(task, episodes)
        if refused is not None:
            raise refused
        return len(batch)

    def _report(self, stream: EpisodeStream, batch: list[_Ended]) -> list[IssuedTask]:
        """``batch`` in one message (retried while the service is away): the next tasks."""
        with_values = stream.value_fn is not None
        return retry(
            lambda: stream.report_many(
                [e.task_id for e in batch],
                [e.reward for e in batch],
                steps=[e.steps for e in batch],
                initial_observations=(
                    [e.initial_observation for e in batch] if with_values else None
                ),
                successes=[e.success for e in batch],
            ),
            self.backoff,
            on_retry=self._count_retry,
        )

    def _one_by_one(
        self, stream: EpisodeStream, batch: list[_Ended]
    ) -> tuple[list[IssuedTask | None], Exception | None]:
        """``batch`` one episode a message: the next tasks (None for a refused one) and
        the first refusal."""
        tasks: list[IssuedTask | None] = []
        refused: Exception | None = None
        for entry in batch:
            try:
                tasks.append(self._report(stream, [entry])[0])
            except (NotFoundError, FailedPreconditionError) as error:
                tasks.append(None)
                refused = refused or error
        return tasks, refused

    # -- closing -----------------------------------------------------------------------

    def _close_connection(self) -> None:
        if os.getpid() != self.pid:
            return  # a forked copy: the parent's connections are not this process's
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.close()
        if self._owns_client:
            self.client.close()

    def close(self) -> None:
        """Send what waits, then end the stream (and close the client the batch made); a
        later send opens them again."""
        try:
            self.send()
        finally:
            self._close_connection()

    def __enter__(self) -> EpisodeBatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
