"""Clients of the teacher service: what a trainer imports.

    from teacher_service.client import TeacherClient

- :mod:`.aio`: :class:`AsyncTeacherClient` and :class:`AsyncEpisodeStream` (asyncio), the
  one implementation: each RPC's request and answer, in the method that sends it;
- :mod:`.sync`: :class:`TeacherClient` and its :class:`EpisodeStream` (blocking), a typed
  facade that runs those coroutines (the same methods, parameters and docstrings);
- :mod:`.calls`: what the client shares with its callers (an episode's result, value answers,
  SampleTask request ids);
- :mod:`.channel`: the channel options (message limits, keepalive, TLS, token);
- :mod:`.retry`: the retry policy (which errors, what backoff).

``student_worker.wrappers.CurriculumWrapper`` builds on :class:`TeacherClient`.
"""

from teacher_service.client.aio import AsyncEpisodeStream, AsyncTeacherClient
from teacher_service.client.calls import ValuesNeededError
from teacher_service.client.sync import EpisodeStream, TeacherClient

__all__ = [
    "AsyncEpisodeStream",
    "AsyncTeacherClient",
    "EpisodeStream",
    "TeacherClient",
    "ValuesNeededError",
]
