"""Execution: scripted grasps from detections, holding, and clean refusals."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest

from schemas.events import Waypoint
from schemas.grasping import grasp_point, top_down_grasp, top_down_orientation
from services.sim.settings import SimSettings
from services.sim.world import InvalidWaypoint, NoScene, SimWorld, UnknownObject
from tests.sim.conftest import SNACKS


def grasp(world, name: str, episode_id: str = "ep-grasp"):
    obs = world.observe([name]).objects[0]
    return world.execute(top_down_grasp(obs), episode_id=episode_id)


def test_top_down_orientation_is_the_waypoint_default_at_yaw_zero():
    assert top_down_orientation(0.0) == pytest.approx(Waypoint(position=(0, 0, 0)).orientation)
    q = top_down_orientation(math.pi / 2)
    assert np.linalg.norm(q) == pytest.approx(1.0)


@pytest.mark.parametrize("name", SNACKS)
def test_each_snack_is_grasped_and_lifted_from_its_detected_position(world, name):
    world.reset(5)
    rest = world.object_pose(name)[0]
    outcome = grasp(world, name)
    assert outcome.completed, outcome.reason
    assert outcome.grasped_object == name and outcome.lifted and outcome.holding == name
    assert outcome.waypoints_reached == 4 and outcome.failure is None
    assert world.object_pose(name)[0][2] > rest[2] + 0.1
    # nothing else moved
    assert outcome.sim_seconds > 1.0 and len(outcome.ee_path) > 10


@pytest.mark.slow
def test_scripted_grasps_of_the_four_snacks_over_20_seeds_succeed_95_percent(world):
    results = []
    for seed in range(20):
        for name in SNACKS:
            world.reset(seed)
            outcome = grasp(world, name, episode_id=f"ep-seed{seed}")
            # the outcome must name the right object whenever it names one
            assert outcome.grasped_object in (None, name), (seed, name, outcome)
            results.append(outcome.completed and outcome.grasped_object == name
                           and outcome.lifted)
    rate = sum(results) / len(results)
    assert rate >= 0.95, f"{sum(results)}/{len(results)} grasps succeeded"


def test_a_held_object_is_carried_and_released(world):
    world.reset(2)
    assert grasp(world, "granola").holding == "granola"
    carry = world.execute([Waypoint(position=(0.35, -0.3, 0.25), gripper_open=False),
                           Waypoint(position=(0.35, -0.3, 0.12), gripper_open=False)])
    assert carry.completed and carry.holding == "granola"
    pos, _ = world.object_pose("granola")
    assert np.linalg.norm(pos[:2] - (0.35, -0.3)) < 0.02
    drop = world.execute([Waypoint(position=(0.35, -0.3, 0.12), gripper_open=True),
                          Waypoint(position=(0.35, -0.3, 0.3), gripper_open=True)])
    assert drop.completed and drop.holding is None
    assert world.object_pose("granola")[0][2] < 0.06   # fell back onto the table
    assert world.observe(["gripper"]).gripper.holding is None


def test_closing_on_nothing_grasps_nothing(world):
    world.reset(0)
    outcome = world.execute([Waypoint(position=(0.3, 0.35, 0.1)),
                             Waypoint(position=(0.3, 0.35, 0.1), gripper_open=False),
                             Waypoint(position=(0.3, 0.35, 0.25), gripper_open=False)])
    assert outcome.completed
    assert outcome.grasped_object is None and not outcome.lifted and outcome.holding is None


def test_unreachable_targets_are_refused_before_moving_and_the_next_grasp_works(world):
    world.reset(6)
    joints, t = world.robot.joint_positions(), world.sim_time
    poses = {n: world.object_pose(n)[0] for n in SNACKS}
    for waypoints, why in [
        ([Waypoint(position=(1.6, 0.0, 0.2))], "out of reach"),
        ([Waypoint(position=(0.5, 0.0, 0.3)), Waypoint(position=(0.0, 0.0, 0.05))],
         "waypoint 1 .* out of reach"),
        ([Waypoint(position=(0.5, 0.0, -0.2))], "below the table"),
    ]:
        outcome = world.execute(waypoints, episode_id="ep-unreachable")
        assert not outcome.completed and outcome.failure == "unreachable"
        assert outcome.waypoints_reached == 0
        assert pytest.approx(0.0) == outcome.sim_seconds
        assert re.search(why, outcome.reason), outcome.reason
        np.testing.assert_array_equal(world.robot.joint_positions(), joints)
        assert world.sim_time == t
    for name in SNACKS:
        np.testing.assert_array_equal(world.object_pose(name)[0], poses[name])
    outcome = grasp(world, "apple")
    assert outcome.completed and outcome.grasped_object == "apple" and outcome.lifted


@pytest.mark.parametrize("waypoint, message", [
    (dict(position=(0.5, float("nan"), 0.2)), "non-finite"),
    (dict(position=(0.5, 0.0, float("inf"))), "non-finite"),
    (dict(position=(0.5, 0.0, 0.2), orientation=(float("nan"), 0, 0, 1)), "non-finite"),
    (dict(position=(0.5, 0.0, 0.2), orientation=(0, 0, 0, 0)), "zero quaternion"),
])
def test_nan_and_degenerate_waypoints_are_errors_and_the_next_grasp_works(world, waypoint, message):
    world.reset(8)
    with pytest.raises(InvalidWaypoint, match=message):
        world.execute([Waypoint(position=(0.4, 0.0, 0.3)), Waypoint(**waypoint)])
    assert world.sim_time == 0.0   # refused before anything moved
    outcome = grasp(world, "chocolate")
    assert outcome.completed and outcome.grasped_object == "chocolate" and outcome.lifted


def test_a_nonexistent_object_is_an_error_and_the_next_grasp_works(world):
    world.reset(10)
    with pytest.raises(UnknownObject, match="no object named 'banana'"):
        world.observe(["banana"])
    outcome = grasp(world, "pasta")
    assert outcome.completed and outcome.grasped_object == "pasta"


def test_pressing_into_the_table_is_a_collision_and_the_world_stays_usable(world):
    world.reset(12)
    free = (0.3, 0.38, 0.003)   # a corner of the table no object is placed on
    outcome = world.execute([Waypoint(position=(0.3, 0.38, 0.15)), Waypoint(position=free)])
    assert not outcome.completed and outcome.failure == "collision"
    assert "table" in outcome.reason and outcome.waypoints_reached == 1
    # the robot can still move away and grasp
    outcome = grasp(world, "granola")
    assert outcome.completed and outcome.grasped_object == "granola" and outcome.lifted


def test_the_arm_hitting_an_object_is_a_collision(world):
    world.reset(0)
    pasta = world.observe(["pasta"]).objects[0]
    x, y, _ = grasp_point(pasta)
    # the palm comes straight down onto the pasta box's top
    outcome = world.execute([Waypoint(position=(x, y, 0.25)), Waypoint(position=(x, y, 0.04))])
    assert not outcome.completed and outcome.failure == "collision"
    assert "pasta" in outcome.reason


def test_a_trajectory_over_its_time_budget_times_out():
    settings = SimSettings(record=False, max_trajectory_seconds=2.0)
    with SimWorld(settings) as world:
        world.reset(0)
        # a slow, long move that cannot finish within the 2 s budget
        outcome = world.execute([Waypoint(position=(0.6, 0.3, 0.3), speed=0.02)])
        assert not outcome.completed and outcome.failure == "timeout"
        assert "2 s" in outcome.reason


def test_calls_before_any_reset_say_so():
    with SimWorld(SimSettings(record=False)) as world:
        with pytest.raises(NoScene, match="reset"):
            world.observe(["apple"])
        with pytest.raises(NoScene):
            world.execute([Waypoint(position=(0.4, 0.0, 0.3))])
