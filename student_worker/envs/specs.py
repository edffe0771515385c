"""Frozen descriptions of the walker bodies, the track and the task box of Stump Tracks.

Everything the stock Gymnasium ``BipedalWalker`` keeps in module constants (leg size,
terrain step, track length, ...) lives here as plain frozen dataclasses, so that each env
instance carries its own copy and a default and a short walker can
share one process. Values follow the reference code, section "Stump
Tracks (the parametric BipedalWalker)", and Portelas et al. (2019), "Teacher algorithms for
curriculum learning of Deep RL in continuously parameterized environments", Section 5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DEFAULT_TASK",
    "STUMP_HEIGHT_RANGE",
    "STUMP_SPACING_RANGE",
    "TASK_HIGH",
    "TASK_LOW",
    "WALKERS",
    "TrackSpec",
    "WalkerSpec",
    "validate_task",
]

# Box2D world units per screen pixel divisor, as in Gymnasium's BipedalWalker.
SCALE = 30.0

STUMP_HEIGHT_RANGE: tuple[float, float] = (0.0, 3.0)
"""mu_h, the mean stump height in terrain steps (the reference: [0, 3])."""
STUMP_SPACING_RANGE: tuple[float, float] = (0.0, 6.0)
"""delta_s, the flat gap between stumps in world units (the reference: [0, 6])."""

TASK_LOW = np.array([STUMP_HEIGHT_RANGE[0], STUMP_SPACING_RANGE[0]])
"""Lower corner of the task box, ordered (stump_height, stump_spacing); read-only."""
TASK_HIGH = np.array([STUMP_HEIGHT_RANGE[1], STUMP_SPACING_RANGE[1]])
"""Upper corner of the task box, ordered (stump_height, stump_spacing); read-only."""
# Shared module-level arrays: freeze them so no caller can move the box for everyone.
TASK_LOW.setflags(write=False)
TASK_HIGH.setflags(write=False)

DEFAULT_TASK: tuple[float, float] = (0.0, 6.0)
"""Task used until one is set: the easiest corner (tiny stumps, widest gaps)."""


@dataclass(frozen=True)
class WalkerSpec:
    """Geometry and motors of a bipedal walker (Gymnasium's values unless noted)."""

    leg_h: float = 34 / SCALE
    """Length of each leg segment (upper and lower), world units."""
    leg_w: float = 8 / SCALE
    """Width of the upper leg; the lower leg is 0.8 of it."""
    leg_down: float = -8 / SCALE
    """Vertical offset of the hip joint below the hull's origin."""
    hull_poly: tuple[tuple[float, float], ...] = (
        (-30 / SCALE, 9 / SCALE),
        (6 / SCALE, 9 / SCALE),
        (34 / SCALE, 1 / SCALE),
        (34 / SCALE, -8 / SCALE),
        (-30 / SCALE, -8 / SCALE),
    )
    """Hull polygon, world units, counter-clockwise."""
    motors_torque: float = 80.0
    """Maximum torque of each joint motor (also scales the torque cost)."""
    speed_hip: float = 4.0
    """Hip motor speed at full action."""
    speed_knee: float = 6.0
    """Knee motor speed at full action."""
    initial_random: float = 5.0
    """Bound of the uniform random horizontal push given to the hull at reset."""


WALKERS: dict[str, WalkerSpec] = {
    # the reference: default walker legs 34/30, short walker legs 17/30 with the same width.
    "default": WalkerSpec(),
    "short": WalkerSpec(leg_h=17 / SCALE),
}
"""The walker morphologies selectable with ``gymnasium.make(..., walker=name)``."""


@dataclass(frozen=True)
class TrackSpec:
    """The flat Stump Tracks terrain (the reference; lengths in terrain steps unless noted)."""

    terrain_step: float = 14 / SCALE
    """Width of one terrain step, world units."""
    terrain_length: int = 200
    """Number of terrain vertices; the ground spans ``terrain_length - 1`` steps."""
    terrain_height: float = 400 / SCALE / 4
    """Height of the flat ground, world units (Gymnasium: VIEWPORT_H / SCALE / 4)."""
    startpad: int = 20
    """Flat steps before the first stump; the walker starts in the middle of them."""
    finish_margin: int = 10
    """The episode ends successfully once the hull is past ``terrain_length - finish_margin``."""
    friction: float = 2.5
    """Friction of the ground and of the stumps."""
    stump_width: float = 1.0
    """Stump width in terrain steps."""
    stump_height_std: float = 0.1
    """Standard deviation of a stump's height around mu_h, terrain steps."""
    min_stump_height: float = 0.05
    """Stumps are at least this high, terrain steps (so mu_h = 0 still leaves bumps)."""
    min_spacing: float = 0.01
    """Smallest flat gap between stumps, world units (delta_s = 0 is clamped to it)."""
    lidar_range: float = 160 / SCALE
    """Reach of the 10 lidar rays, world units."""

    @property
    def finish_x(self) -> float:
        """World x the hull must pass for the episode to end successfully."""
        return (self.terrain_length - self.finish_margin) * self.terrain_step

    @property
    def end_x(self) -> float:
        """World x of the last ground vertex."""
        return (self.terrain_length - 1) * self.terrain_step


def _check_in_range(name: str, value: float, bounds: tuple[float, float]) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"{name} must be a number in [{bounds[0]}, {bounds[1]}], got {value!r}"
        ) from e
    if not math.isfinite(value) or not bounds[0] <= value <= bounds[1]:
        raise ValueError(
            f"{name} must be a finite number in [{bounds[0]}, {bounds[1]}], got {value}"
        )
    return value


def validate_task(stump_height: float, stump_spacing: float) -> tuple[float, float]:
    """Return the task as two floats, or raise ``ValueError`` naming the bad parameter.

    ``stump_height`` (mu_h) must lie in [0, 3] terrain steps and ``stump_spacing``
    (delta_s) in [0, 6] world units; NaN and infinities are rejected.
    """
    return (
        _check_in_range("stump_height", stump_height, STUMP_HEIGHT_RANGE),
        _check_in_range("stump_spacing", stump_spacing, STUMP_SPACING_RANGE),
    )
