"""Stump Tracks terrain: a flat ground with a row of stumps drawn from the task.

the reference, "Stump Tracks": a flat start pad of 20 terrain steps, then stumps one terrain
step wide and ``max(0.05, N(mu_h, 0.1))`` terrain steps high, separated by flat stretches of
``delta_s`` world units (at least 0.01). The ground has no roughness and the stock
``hardcore`` obstacles (pits, stairs, random stumps) never appear.

Stumps are placed in continuous world coordinates, not snapped to the terrain-step grid, so
a spacing of 0.3 world units really is 0.3 (the grid step is 14/30 = 0.47).

The ground keeps Gymnasium's geometry, one edge per terrain step, but as fixtures of one
static body (and all stumps as fixtures of another): pybox2d's body creation dominated the
reset. Both choices were checked against the stock layout with Gymnasium's heuristic
controller: fixtures created left to right (Gymnasium's order) give bit-identical
trajectories, while a single long edge, or the same edges created right to left, changed the
walker's first steps and its gaits (on the easiest task, 0 instead of 5 of 8 seeds reached
the finish). This env is meant to be the stock walker on another track, so neither is used.

Randomness comes only from the generator passed in (the env's seeded ``np_random``): the
2019 reference drew stumps from global numpy, so its tracks were not reproducible.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from student_worker.envs.specs import TrackSpec

__all__ = ["Terrain", "build_terrain", "sample_stumps"]

_GROUND_COLOR = (102, 153, 76)
_GROUND_LINE_COLOR = (76, 230, 76)
_STUMP_COLORS = ((255, 255, 255), (153, 153, 153))  # fill, outline: Gymnasium's stumps


def sample_stumps(
    rng: np.random.Generator, stump_height: float, stump_spacing: float, track: TrackSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Left x and height (both world units) of every stump on the track.

    Stumps start right after the start pad and repeat every ``width + max(min_spacing,
    stump_spacing)`` until the next one would overhang the end of the ground.
    """
    width = track.stump_width * track.terrain_step
    period = width + max(track.min_spacing, stump_spacing)
    first_x = track.startpad * track.terrain_step
    n = int((track.end_x - first_x - width) // period) + 1
    x = first_x + period * np.arange(n)
    heights_in_steps = np.maximum(
        track.min_stump_height, rng.normal(stump_height, track.stump_height_std, size=n)
    )
    return x, heights_in_steps * track.terrain_step


@dataclass
class Terrain:
    """The Box2D bodies of a track plus what Gymnasium's renderer reads."""

    bodies: list[Any]
    """Two static bodies, the ground and the stumps, each with ``color1``/``color2``."""
    terrain_x: list[float]
    """x of each terrain vertex (kept for parity with Gymnasium's env attributes)."""
    terrain_y: list[float]
    """y of each terrain vertex."""
    terrain_poly: list[tuple[list[tuple[float, float]], tuple[int, int, int]]]
    """One filled ground polygon per terrain step, so the renderer can cull off-screen ones."""


def build_terrain(
    world: Any,
    track: TrackSpec,
    stump_x: np.ndarray,
    stump_heights: np.ndarray,
    edge_fd: Any,
    polygon_fd: Any,
) -> Terrain:
    """Create the ground and the stumps in ``world`` from fixture defs owned by the env.

    ``edge_fd`` and ``polygon_fd`` are the env's own ``fixtureDef`` objects (see
    :func:`student_worker.envs.bodies.make_fixtures`: terrain collision category, track
    friction); their shapes are overwritten here, as Gymnasium does.
    """
    y = track.terrain_height
    terrain_x = [i * track.terrain_step for i in range(track.terrain_length)]
    terrain_y = [y] * track.terrain_length
    # One static body per kind, one fixture per piece: Box2D collides fixture by fixture,
    # so this is Gymnasium's geometry, without the cost of ~300 pybox2d bodies.
    ground = world.CreateStaticBody()
    ground.color1 = ground.color2 = _GROUND_LINE_COLOR
    terrain_poly = []
    # Left to right, as Gymnasium creates its edge bodies: with this order the walker's
    # trajectories are bit-identical to one body per edge; creating them right to left
    # changes the order Box2D solves the foot's contacts in and, through it, the gaits.
    for x0, x1 in itertools.pairwise(terrain_x):
        edge_fd.shape.vertices = [(x0, y), (x1, y)]
        ground.CreateFixture(edge_fd)
        terrain_poly.append(([(x0, y), (x1, y), (x1, 0.0), (x0, 0.0)], _GROUND_COLOR))

    stumps = world.CreateStaticBody()
    stumps.color1, stumps.color2 = _STUMP_COLORS
    width = track.stump_width * track.terrain_step
    for x, h in zip(stump_x.tolist(), stump_heights.tolist(), strict=True):
        polygon_fd.shape.vertices = [(x, y), (x + width, y), (x + width, y + h), (x, y + h)]
        stumps.CreateFixture(polygon_fd)
    bodies = [ground, stumps]
    return Terrain(bodies, terrain_x, terrain_y, terrain_poly)
