"""Pictures of Stump Tracks: a PNG of a track with the walker on it, or a GIF of an episode.

Rendering uses Gymnasium's ``rgb_array`` mode, which draws on an off-screen pygame surface
and needs no display, so this works headless without setting ``SDL_VIDEODRIVER``. Images are
written with Pillow (installed with matplotlib, a project dependency).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from student_worker.envs.stump_tracks import StumpTracks

__all__ = ["render_episode_gif", "render_track_png", "save_gif", "save_png"]

Policy = Callable[[np.ndarray], np.ndarray]


def save_png(frame: np.ndarray, path: str | Path) -> Path:
    """Write one ``(height, width, 3)`` uint8 RGB frame as a PNG; returns the path."""
    from PIL import Image

    path = Path(path)
    Image.fromarray(_check_frame(frame)).save(path, format="PNG")
    return path


def save_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 25.0) -> Path:
    """Write RGB frames as a looping GIF played at ``fps``; returns the path."""
    from PIL import Image

    if not frames:
        raise ValueError("save_gif needs at least one frame")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    images = [Image.fromarray(_check_frame(f)) for f in frames]
    path = Path(path)
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
    )
    return path


def render_track_png(
    path: str | Path,
    *,
    stump_height: float,
    stump_spacing: float,
    walker: str = "default",
    seed: int = 0,
) -> Path:
    """Draw the track of ``(stump_height, stump_spacing)`` with the walker at its start."""
    env = StumpTracks(
        render_mode="rgb_array",
        walker=walker,
        stump_height=stump_height,
        stump_spacing=stump_spacing,
    )
    try:
        env.reset(seed=seed)
        frame = env.render()
        assert frame is not None  # rgb_array mode always returns a frame
        return save_png(frame, path)
    finally:
        env.close()


def render_episode_gif(
    path: str | Path,
    policy: Policy | None = None,
    *,
    stump_height: float,
    stump_spacing: float,
    walker: str = "default",
    seed: int = 0,
    max_steps: int = 400,
    frame_every: int = 2,
) -> Path:
    """Animate one episode (zero torques when ``policy`` is None) and write it as a GIF.

    One frame is kept every ``frame_every`` steps (the env runs at 50 steps/s, the GIF plays
    in real time) until the episode ends or ``max_steps`` steps have run.
    """
    if frame_every < 1:
        raise ValueError(f"frame_every must be >= 1, got {frame_every}")
    env = StumpTracks(
        render_mode="rgb_array",
        walker=walker,
        stump_height=stump_height,
        stump_spacing=stump_spacing,
    )
    try:
        obs, _ = env.reset(seed=seed)
        frames = [_render(env)]
        for t in range(1, max_steps + 1):
            action = np.zeros(4, dtype=np.float32) if policy is None else policy(obs)
            obs, _, terminated, truncated, _ = env.step(action)
            if t % frame_every == 0 or terminated or truncated:
                frames.append(_render(env))
            if terminated or truncated:
                break
        fps = env.metadata["render_fps"] / frame_every
        return save_gif(frames, path, fps=fps)
    finally:
        env.close()


def _render(env: gym.Env[Any, Any]) -> np.ndarray:
    frame = env.render()
    assert frame is not None  # rgb_array mode always returns a frame
    return np.asarray(frame)


def _check_frame(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an (height, width, 3) RGB frame, got shape {frame.shape}")
    # Gymnasium's frame is a transposed view of the pygame surface: make it contiguous.
    return np.ascontiguousarray(frame, dtype=np.uint8)
