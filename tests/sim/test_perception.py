"""Perception: what the cameras see matches the simulation's ground truth."""
from __future__ import annotations

import math
import time

import numpy as np
import pybullet as pb
import pytest

from schemas.sim import WorkspaceGrid
from services.sim.world import UnknownObject
from tests.sim.conftest import SNACKS


@pytest.mark.parametrize("seed", [0, 11])
def test_detections_match_the_true_object_poses(world, seed):
    world.reset(seed)
    reply = world.observe(list(SNACKS))
    assert [o.name for o in reply.objects] == list(SNACKS)  # in the order asked
    for obs in reply.objects:
        true_pos, _ = world.object_pose(obs.name)
        size = world.objects[obs.name].spec.size
        centre = (np.array(obs.aabb_min) + np.array(obs.aabb_max)) / 2
        assert np.linalg.norm(centre[:2] - true_pos[:2]) < 0.01, obs.name
        assert abs(obs.aabb_max[2] - size[2]) < 0.01, obs.name   # top of the object
        assert obs.aabb_min[2] > -0.005                          # nothing below the table
        lo, hi = np.array(obs.aabb_min), np.array(obs.aabb_max)
        assert np.all(lo - 0.005 <= true_pos[:3]) and np.all(true_pos[:3] <= hi + 0.005)
        assert obs.n_points >= 100, obs.name
        assert len(obs.points) == min(256, obs.n_points)
        pts = np.array(obs.points)
        # every point belongs to this object: within its bounding sphere
        radius = 0.5 * math.sqrt(sum(s * s for s in size)) + 0.005
        assert np.all(np.linalg.norm(pts - true_pos, axis=1) < radius), obs.name


def test_occupancy_voxels_hold_the_points_in_the_stated_grid(world):
    world.reset(4)
    reply = world.observe(["granola"], max_points=20_000)
    obs, grid = reply.objects[0], reply.workspace
    assert grid.bounds_min == (0.1, -0.5, 0.0) and grid.voxels == (100, 100, 100)
    assert obs.n_points == len(obs.points)  # max_points above the count: all points sent
    voxels = {tuple(v) for v in obs.occupancy}
    # The wire rounds points to 0.1 mm, which can move a point sitting on a cell
    # boundary into the next cell: compare with that slack.
    of_points = [grid.world_to_voxel(p) for p in obs.points]
    assert sum(v in voxels for v in of_points) >= 0.98 * len(of_points)
    size = np.array(grid.voxel_size)
    points = np.array(obs.points)
    for v in voxels:
        centre = np.array(grid.voxel_to_world(v))
        nearest = np.min(np.max(np.abs(points - centre) / size, axis=1))
        assert nearest <= 0.5 + 0.02, v


def test_workspace_grid_maps_voxels_and_metres_both_ways():
    grid = WorkspaceGrid(bounds_min=(0.0, -1.0, 0.0), bounds_max=(1.0, 1.0, 0.5), voxels=(10, 20, 5))
    assert grid.voxel_size == pytest.approx((0.1, 0.1, 0.1))
    assert grid.world_to_voxel((0.05, -0.95, 0.49)) == (0, 0, 4)
    assert grid.voxel_to_world((0, 0, 4)) == pytest.approx((0.05, -0.95, 0.45))
    assert grid.world_to_voxel((5.0, 5.0, -5.0)) == (9, 19, 0)   # clipped into the grid
    with pytest.raises(ValueError):
        WorkspaceGrid(bounds_min=(0, 0, 0), bounds_max=(1, 0, 1))


def test_grasp_yaw_follows_the_bar_and_round_things_have_none(world):
    world.reset(9)
    reply = world.observe(["chocolate", "apple", "granola"])
    chocolate, apple, granola = reply.objects
    _, orn = world.object_pose("chocolate")
    true_yaw = pb.getEulerFromQuaternion(orn)[2]
    diff = (chocolate.grasp_yaw - true_yaw) % math.pi
    assert min(diff, math.pi - diff) < math.radians(10)
    assert apple.grasp_yaw is None and granola.grasp_yaw is None


def test_gripper_and_table_are_observable(world):
    world.reset(1)
    reply = world.observe(["gripper", "table"])
    gripper, table = reply.objects
    ee_pos, ee_orn = world.robot.ee_pose()
    assert gripper.position == pytest.approx(tuple(ee_pos), abs=1e-6)
    assert reply.gripper.position == pytest.approx(tuple(ee_pos), abs=1e-6)
    assert reply.gripper.is_open and reply.gripper.holding is None
    assert reply.gripper.opening == pytest.approx(0.08, abs=0.002)
    assert np.all(np.array(gripper.aabb_min) <= ee_pos + 0.02)
    assert abs(table.aabb_max[2]) < 0.003 and table.n_points > 1000
    assert reply.table.top_z == 0.0


def test_unknown_names_are_an_error_not_a_guess(world):
    world.reset(0)
    for name in ("banana", "Apple", "apple ", "choc"):
        with pytest.raises(UnknownObject, match=r"no object named .*apple, chocolate"):
            world.observe(["pasta", name])


def test_repeated_observations_of_one_state_are_served_from_the_frame_cache(world):
    world.reset(3)
    start = time.perf_counter()
    first = world.observe(list(SNACKS))
    fresh = time.perf_counter() - start
    start = time.perf_counter()
    second = world.observe(list(SNACKS))
    cached = time.perf_counter() - start
    assert first.objects == second.objects
    assert first.perception_seconds > 0 and second.perception_seconds == 0
    assert cached < fresh / 5
    # a moved robot is a new state: new frames
    from schemas.events import Waypoint
    world.execute([Waypoint(position=(0.45, 0.0, 0.3))])
    third = world.observe(list(SNACKS))
    assert third.perception_seconds > 0
