"""The Stump Tracks walker environment, registered with Gymnasium as ``StumpTracks-v0``.

Importing this package registers the env (once per process)::

    import gymnasium as gym
    import student_worker.envs  # noqa: F401  (registers StumpTracks-v0)

    env = gym.make("StumpTracks-v0", walker="short")  # or walker="default"
    obs, info = env.reset(seed=0, options={"stump_height": 1.5, "stump_spacing": 3.0})

``gym.make`` wraps the env in a ``TimeLimit`` of 2000 steps (the reference). The task
persists across resets until changed by ``reset(options=...)`` or
``env.unwrapped.set_task(h, s)``. See :mod:`student_worker.envs.stump_tracks`.
"""

from __future__ import annotations

import gymnasium

from student_worker.envs.rendering import (
    render_episode_gif,
    render_track_png,
    save_gif,
    save_png,
)
from student_worker.envs.specs import (
    DEFAULT_TASK,
    STUMP_HEIGHT_RANGE,
    STUMP_SPACING_RANGE,
    TASK_HIGH,
    TASK_LOW,
    WALKERS,
    TrackSpec,
    WalkerSpec,
    validate_task,
)
from student_worker.envs.stump_tracks import StumpTracks

__all__ = [
    "DEFAULT_TASK",
    "ENV_ID",
    "MAX_EPISODE_STEPS",
    "STUMP_HEIGHT_RANGE",
    "STUMP_SPACING_RANGE",
    "TASK_HIGH",
    "TASK_LOW",
    "WALKERS",
    "StumpTracks",
    "TrackSpec",
    "WalkerSpec",
    "render_episode_gif",
    "render_track_png",
    "save_gif",
    "save_png",
    "validate_task",
]

ENV_ID = "StumpTracks-v0"
MAX_EPISODE_STEPS = 2000
"""Episode step limit (the reference), applied by ``gym.make`` as a ``TimeLimit``."""

# Guarded so that importlib.reload (or a second import path) does not warn about re-registering.
if ENV_ID not in gymnasium.registry:
    gymnasium.register(
        id=ENV_ID,
        entry_point="student_worker.envs.stump_tracks:StumpTracks",
        max_episode_steps=MAX_EPISODE_STEPS,
        kwargs={"walker": "default"},
    )
