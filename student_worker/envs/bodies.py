"""Box2D fixtures and the walker's body, built from a :class:`WalkerSpec` per env instance.

Gymnasium's BipedalWalker builds its hull and legs from module constants (``LEG_H``,
``HULL_FD``, ...), so two morphologies cannot coexist in one process. Here the same body
(hull, two legs of two segments, four motorised revolute joints, Gymnasium's joint limits and
colours) is built from the spec's values, which is all the reference's short walker needs:
leg segments of 17/30 instead of 34/30, same width.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from Box2D.b2 import edgeShape, fixtureDef, polygonShape, revoluteJointDef

from student_worker.envs.specs import TrackSpec, WalkerSpec

__all__ = ["Fixtures", "Walker", "build_walker", "make_fixtures"]

# Collision categories (Gymnasium's): walker parts only collide with the terrain, never with
# each other, and the lidar only reports terrain-category fixtures, stumps included.
TERRAIN_CATEGORY = 0x0001
WALKER_CATEGORY = 0x0020


@dataclass
class Fixtures:
    """The ``fixtureDef`` objects one env uses; Box2D objects, so rebuilt, never pickled."""

    hull: Any
    upper_leg: Any
    lower_leg: Any
    ground_edge: Any
    stump_polygon: Any


def make_fixtures(walker: WalkerSpec, track: TrackSpec) -> Fixtures:
    """Fixture definitions for ``walker`` on ``track`` (Gymnasium's densities and masks)."""
    body_filter = {"categoryBits": WALKER_CATEGORY, "maskBits": TERRAIN_CATEGORY}
    return Fixtures(
        hull=fixtureDef(
            shape=polygonShape(vertices=list(walker.hull_poly)),
            density=5.0,
            friction=0.1,
            restitution=0.0,
            **body_filter,
        ),
        upper_leg=fixtureDef(
            shape=polygonShape(box=(walker.leg_w / 2, walker.leg_h / 2)),
            density=1.0,
            restitution=0.0,
            **body_filter,
        ),
        lower_leg=fixtureDef(
            shape=polygonShape(box=(0.8 * walker.leg_w / 2, walker.leg_h / 2)),
            density=1.0,
            restitution=0.0,
            **body_filter,
        ),
        ground_edge=fixtureDef(
            shape=edgeShape(vertices=[(0, 0), (1, 1)]),
            friction=track.friction,
            categoryBits=TERRAIN_CATEGORY,
        ),
        # Stumps are terrain: same friction, same category, so feet grip them, the hull
        # touching one ends the episode and the lidar sees them.
        stump_polygon=fixtureDef(
            shape=polygonShape(vertices=[(0, 0), (1, 0), (1, -1), (0, -1)]),
            friction=track.friction,
            categoryBits=TERRAIN_CATEGORY,
        ),
    )


@dataclass
class Walker:
    """The walker's bodies, in Gymnasium's order (upper0, lower0, upper1, lower1)."""

    hull: Any
    legs: list[Any]
    joints: list[Any]
    """hip0, knee0, hip1, knee1: the four action dimensions, in order."""


def build_walker(
    world: Any,
    walker: WalkerSpec,
    track: TrackSpec,
    fixtures: Fixtures,
    rng: np.random.Generator,
) -> Walker:
    """Create the walker standing in the middle of the start pad, as Gymnasium does.

    The start pose scales with the leg length: the hull starts ``2 * leg_h`` above the
    ground and the segments hang below it, so the short walker starts on its feet too (its
    feet start exactly as far above the ground as the default walker's).
    """
    init_x = track.terrain_step * track.startpad / 2
    init_y = track.terrain_height + 2 * walker.leg_h
    hull = world.CreateDynamicBody(position=(init_x, init_y), fixtures=fixtures.hull)
    hull.color1 = (127, 51, 229)
    hull.color2 = (76, 76, 127)
    # Gymnasium's random start: a small horizontal push, from the env's seeded generator.
    push = rng.uniform(-walker.initial_random, walker.initial_random)
    hull.ApplyForceToCenter((push, 0), True)

    legs: list[Any] = []
    joints: list[Any] = []
    h = walker.leg_h
    for side in (-1, +1):
        color1 = (153 - side * 25, 76 - side * 25, 127 - side * 25)
        color2 = (102 - side * 25, 51 - side * 25, 76 - side * 25)
        upper = world.CreateDynamicBody(
            position=(init_x, init_y - h / 2 - walker.leg_down),
            angle=side * 0.05,
            fixtures=fixtures.upper_leg,
        )
        upper.color1, upper.color2 = color1, color2
        hip = revoluteJointDef(
            bodyA=hull,
            bodyB=upper,
            localAnchorA=(0, walker.leg_down),
            localAnchorB=(0, h / 2),
            enableMotor=True,
            enableLimit=True,
            maxMotorTorque=walker.motors_torque,
            motorSpeed=side,
            lowerAngle=-0.8,
            upperAngle=1.1,
        )
        legs.append(upper)
        joints.append(world.CreateJoint(hip))

        lower = world.CreateDynamicBody(
            position=(init_x, init_y - h * 3 / 2 - walker.leg_down),
            angle=side * 0.05,
            fixtures=fixtures.lower_leg,
        )
        lower.color1, lower.color2 = color1, color2
        knee = revoluteJointDef(
            bodyA=upper,
            bodyB=lower,
            localAnchorA=(0, -h / 2),
            localAnchorB=(0, h / 2),
            enableMotor=True,
            enableLimit=True,
            maxMotorTorque=walker.motors_torque,
            motorSpeed=1,
            lowerAngle=-1.6,
            upperAngle=-0.1,
        )
        lower.ground_contact = False  # read by Gymnasium's ContactDetector
        legs.append(lower)
        joints.append(world.CreateJoint(knee))
    return Walker(hull, legs, joints)
