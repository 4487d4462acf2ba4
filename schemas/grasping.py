"""A scripted top-down grasp from a detection: the baseline the planner has to match.

Pure functions of an :class:`~schemas.sim.ObjectObservation` (no PyBullet), so the
planner, the tests and the benchmark can all build the same waypoints from what the
cameras saw.
"""
from __future__ import annotations

import math

from schemas.events import Waypoint
from schemas.sim import ObjectObservation

#: The Panda's palm is 3.5 cm above its grasp point: a grasp point deeper than this below
#: an object's top would push the palm into it (1 cm to spare).
HAND_CLEARANCE = 0.025
#: The fingertips reach this far below the grasp point; keep them off the table.
FINGERTIP_CLEARANCE = 0.015


def top_down_orientation(yaw: float = 0.0) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of the gripper pointing straight down, turned by ``yaw``.

    Euler (pi, 0, yaw): yaw 0 is the Waypoint default (1, 0, 0, 0), whose fingers close
    along world y.
    """
    return (math.cos(yaw / 2.0), math.sin(yaw / 2.0), 0.0, 0.0)


def grasp_point(obs: ObjectObservation, table_top: float = 0.0) -> tuple[float, float, float]:
    """Where to put the grasp point: half-way up the detected box, but high enough that
    the hand clears a tall object's top and the fingertips clear the table."""
    x = 0.5 * (obs.aabb_min[0] + obs.aabb_max[0])
    y = 0.5 * (obs.aabb_min[1] + obs.aabb_max[1])
    top = obs.aabb_max[2]
    # The cameras may not see the very bottom; the object stands on the table.
    middle = 0.5 * (table_top + top)
    z = max(middle, top - HAND_CLEARANCE, table_top + FINGERTIP_CLEARANCE)
    return (x, y, z)


def top_down_grasp(obs: ObjectObservation, *, table_top: float = 0.0,
                   approach: float = 0.12, lift: float = 0.15,
                   speed: float | None = None, descend_speed: float = 0.15) -> list[Waypoint]:
    """Waypoints: above the object (open), down to it, close, lift straight up."""
    x, y, z = grasp_point(obs, table_top)
    orientation = top_down_orientation(obs.grasp_yaw or 0.0)
    above = (x, y, z + approach)
    return [
        Waypoint(position=above, orientation=orientation, gripper_open=True, speed=speed),
        Waypoint(position=(x, y, z), orientation=orientation, gripper_open=True,
                 speed=descend_speed),
        Waypoint(position=(x, y, z), orientation=orientation, gripper_open=False),
        Waypoint(position=(x, y, z + lift), orientation=orientation, gripper_open=False,
                 speed=descend_speed),
    ]


#: How far above a receptacle's rim the bottom of a carried object is let go (m).
DROP_CLEARANCE = 0.04


def release_height(receptacle: ObjectObservation, held: ObjectObservation,
                   table_top: float = 0.0, clearance: float = DROP_CLEARANCE) -> float:
    """The grasp point's height at which an object held by :func:`top_down_grasp` hangs
    ``clearance`` above the receptacle's rim: the rim, plus how far the object reached
    below its grasp point when it stood on the table, plus the clearance."""
    below = grasp_point(held, table_top)[2] - table_top
    return receptacle.aabb_max[2] + below + clearance


def place_into(receptacle: ObjectObservation, held: ObjectObservation, *,
               table_top: float = 0.0, clearance: float = DROP_CLEARANCE,
               speed: float | None = None, yaw: float | None = None) -> list[Waypoint]:
    """Waypoints after :func:`top_down_grasp` of ``held``: carry it above the middle of
    ``receptacle`` (``held`` as detected before the grasp), let go, and rise clear."""
    x = 0.5 * (receptacle.aabb_min[0] + receptacle.aabb_max[0])
    y = 0.5 * (receptacle.aabb_min[1] + receptacle.aabb_max[1])
    z = release_height(receptacle, held, table_top, clearance)
    orientation = top_down_orientation((held.grasp_yaw or 0.0) if yaw is None else yaw)
    return [
        Waypoint(position=(x, y, z), orientation=orientation, gripper_open=False, speed=speed),
        Waypoint(position=(x, y, z), orientation=orientation, gripper_open=True),
        Waypoint(position=(x, y, z + 0.08), orientation=orientation, gripper_open=True,
                 speed=speed),
    ]
