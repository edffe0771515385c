"""What the client shares with its callers: an episode's result on the wire, the answer to
a value request, and SampleTask's request ids.

Each RPC's request and the reading of its answer are written once, in the method of
:class:`~teacher_service.client.aio.AsyncTeacherClient` that sends it (the blocking
:class:`~teacher_service.client.sync.TeacherClient` drives those methods).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from teacher_service.api import teacher_pb2 as pb
from teacher_service.models import ValueRequest

__all__ = [
    "MAX_VALUE_ROUNDS",
    "ValueFunction",
    "ValuesNeededError",
    "new_request_id",
    "result",
    "value_answer",
    "values_asked_too_often",
]


def new_request_id() -> str:
    """A fresh SampleTask request id (keep it across your own retries of that call)."""
    return uuid.uuid4().hex


ValueFunction = Callable[[np.ndarray], Any]
"""``value_fn(observations) -> values``: the student's value estimates under its current
policy, one per row of ``observations`` (an ``(n, observation size)`` array of the initial
observations its reports sent), for a teacher that learns from them (Self-Paced)."""

MAX_VALUE_ROUNDS = 4
"""Value requests one report answers before the client gives up (each is answered at
once; another one follows only if the student's buffer changed in between)."""


class ValuesNeededError(RuntimeError):
    """The student's teacher needs value estimates (a ValueRequest) and the call was
    given no ``value_fn``; the report was not applied."""


def value_answer(request: ValueRequest, value_fn: ValueFunction | None) -> pb.ValueAnswer:
    """The answer to ``request``: ``value_fn`` of its observations, checked."""
    count = len(request.observations)
    if value_fn is None:
        raise ValuesNeededError(
            f"the teacher asks for the student's values of {count} initial observations "
            "(it learns from value estimates, e.g. self-paced): pass value_fn=, a function "
            "of an (n, observation size) array returning n values of the current policy"
        )
    values = np.asarray(value_fn(request.observations), dtype=np.float64).reshape(-1)
    if values.size != count:
        raise ValueError(f"value_fn returned {values.size} values for {count} observations")
    return pb.ValueAnswer(request_id=request.request_id, values=values.tolist())


def values_asked_too_often(rounds: int) -> RuntimeError:
    return RuntimeError(
        f"the teacher service asked for value estimates {rounds} times for one report "
        "(the student's other reports kept changing what it needs)"
    )


def result(
    task_id: str,
    reward: float,
    task: Sequence[float] | np.ndarray | None,
    steps: int = 0,
    initial_observation: Any = None,
    answer: pb.ValueAnswer | None = None,
    success: bool | None = None,
) -> pb.EpisodeResult:
    """An EpisodeResult; ``steps`` and ``initial_observation`` (flattened) only matter to
    a teacher that learns from value estimates, ``answer`` answers its ValueRequest,
    ``success`` (None: not said) to a teacher that learns from a binary success."""
    values = [] if task is None else [float(x) for x in np.asarray(task).ravel()]
    message = pb.EpisodeResult(task_id=task_id, reward=float(reward), task=values)
    if steps:
        message.steps = int(steps)
    if initial_observation is not None:
        flat = np.asarray(initial_observation, dtype=np.float64).ravel()
        message.initial_observation.extend(flat.tolist())
    if answer is not None:
        message.values.CopyFrom(answer)
    if success is not None:
        message.success = bool(success)
    return message
