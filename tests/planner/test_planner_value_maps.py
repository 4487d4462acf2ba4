"""Value maps and planning on synthetic scenes (no sim, no model)."""
import numpy as np
import pytest

from services.planner import path_planning as pp
from services.planner import value_maps as vm


def affordance_at(*voxels):
    m = vm.empty_map("affordance")
    for v in voxels:
        m[v] = 1.0
    return m


def test_empty_maps_hold_their_neutral_values():
    assert vm.empty_map("affordance").sum() == 0
    assert (vm.empty_map("gripper") == 1).all()          # open everywhere
    assert (vm.empty_map("velocity") == 1).all()
    rot = vm.empty_map("rotation")
    assert rot.shape == (100, 100, 100, 4) and tuple(rot[3, 4, 5]) == vm.DEFAULT_ROTATION
    with pytest.raises(ValueError, match="unknown map kind"):
        vm.empty_map("colour")


def test_set_voxel_by_radius_marks_a_ball():
    m = vm.set_voxel_by_radius(vm.empty_map("avoidance"), (50, 50, 50), 3, 1.0)
    marked = np.argwhere(m > 0)
    assert len(marked) == 123  # lattice points within radius 3
    assert np.abs(marked - 50).max() == 3
    # clamped at the border, not wrapped
    edge = vm.set_voxel_by_radius(vm.empty_map("avoidance"), (0, 0, 0), 2, 1.0)
    assert edge[0, 0, 0] == 1 and edge[99, 99, 99] == 0


def test_validate_map_refuses_wrong_shapes_and_nan():
    with pytest.raises(ValueError, match="shape"):
        vm.validate_map("affordance", np.zeros((10, 10, 10)))
    bad = vm.empty_map("velocity")
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        vm.validate_map("velocity", bad)
    with pytest.raises(ValueError, match="voxel map"):
        vm.validate_map("gripper", 1)


def test_workspace_round_trip():
    ws = vm.Workspace((0.0, -0.5, 0.6), (1.0, 0.5, 1.6))
    assert ws.to_voxel((0.505, 0.0, 0.605)) == (50, 50, 0)
    assert np.allclose(ws.to_world((50, 50, 0)), (0.505, 0.005, 0.605))
    assert ws.cm_to_voxels(10, "z") == pytest.approx(10)
    with pytest.raises(ValueError):
        vm.Workspace((0, 0, 0), (0, 1, 1))


def test_straight_path_reaches_the_target_in_free_space():
    result = pp.plan((50, 50, 80), {"affordance": affordance_at((50, 20, 10))}, None)
    assert tuple(result.raw_path[0]) == (50, 50, 80)
    assert tuple(result.raw_path[-1]) == (50, 20, 10)
    assert np.allclose(result.path_voxels[-1], (50, 20, 10))
    # nearly straight: the search expands little more than the path itself
    assert result.expansions < 3 * len(result.raw_path)
    assert len(result.path_voxels) <= pp.PlannerWeights().max_waypoints


def test_path_goes_around_an_obstacle_and_keeps_a_margin():
    occupancy = np.zeros((100, 100, 100), bool)
    occupancy[30:70, 35:38, 0:60] = True                 # a wall between start and target
    result = pp.plan((50, 50, 20), {"affordance": affordance_at((50, 20, 10))}, occupancy)
    dilated = pp.obstacle_mask(occupancy, pp.PlannerWeights().obstacle_dilation)
    assert not any(dilated[tuple(v)] for v in result.raw_path[1:])
    assert tuple(result.raw_path[-1]) == (50, 20, 10)


def test_avoidance_map_bends_the_path():
    target = affordance_at((80, 50, 50))
    straight = pp.plan((20, 50, 50), {"affordance": target}, None)
    avoid = vm.set_voxel_by_radius(vm.empty_map("avoidance"), (50, 50, 50), 8, 1.0)
    bent = pp.plan((20, 50, 50), {"affordance": target, "avoidance": avoid}, None)
    def closest(path):
        return np.linalg.norm(path - np.array([50, 50, 50]), axis=1).min()
    assert closest(straight.raw_path) < 1.0
    assert closest(bent.raw_path) > 8.0


def test_walled_in_target_is_a_planning_error():
    occupancy = np.zeros((100, 100, 100), bool)
    occupancy[40:61, 40:61, 40:61] = True
    occupancy[45:56, 45:56, 45:56] = False
    with pytest.raises(pp.PlanningError):
        pp.plan((10, 10, 10), {"affordance": affordance_at((50, 50, 50))}, occupancy,
                pp.PlannerWeights(obstacle_dilation=0, max_expansions=2_000_000))


def test_empty_affordance_is_a_planning_error():
    with pytest.raises(pp.PlanningError, match="empty"):
        pp.plan((10, 10, 10), {"affordance": vm.empty_map("affordance")}, None)


def test_gripper_rotation_and_speed_are_read_from_the_maps():
    target = affordance_at((50, 50, 10))
    gripper = vm.set_voxel_by_radius(vm.empty_map("gripper"), (50, 50, 10), 2, 0.0)
    velocity = vm.empty_map("velocity")
    velocity[:, :, :30] = 0.5                             # slow near the table
    rotation = vm.empty_map("rotation")
    rotation[:, :, :] = (0.0, 0.0, 0.0, 2.0)              # not unit: must be normalised
    result = pp.plan((50, 50, 60), {"affordance": target, "gripper": gripper,
                                    "velocity": velocity, "rotation": rotation}, None)
    assert result.gripper_open[0] and not result.gripper_open[-1]
    base = pp.PlannerWeights().base_speed
    assert result.speeds[0] == pytest.approx(base) and result.speeds[-1] == pytest.approx(0.5 * base)
    assert result.rotations[-1] == pytest.approx((0.0, 0.0, 0.0, 1.0))
    ws = vm.Workspace((0.0, -0.5, 0.0), (1.0, 0.5, 1.0))
    waypoints = pp.to_world_waypoints(result, ws)
    assert waypoints[-1].gripper_open is False
    assert np.allclose(waypoints[-1].position, ws.to_world((50, 50, 10)))


@pytest.mark.parametrize("where", ["interior", "at the grid's edges", "empty", "everywhere"])
def test_smoothing_and_dilation_on_the_support_equal_the_whole_grid(where):
    """The cost map's Gaussian and the obstacles' dilation run on the nonzero voxels'
    box only; the numbers must be the whole grid's, bit for bit."""
    from scipy import ndimage

    rng = np.random.default_rng(7)
    mask = np.zeros(vm.MAP_SHAPE, dtype=bool)
    if where == "interior":
        mask[30:38, 55:61, 0:9] = True            # a snack-sized block on the table
        mask[70, 20, 40] = True                   # and a lone voxel
    elif where == "at the grid's edges":
        mask[0:3, 97:100, 40:45] = True
        mask[99, 0, 99] = True
    elif where == "everywhere":
        mask = rng.random(vm.MAP_SHAPE) < 0.01
    values = mask.astype(np.float32) * rng.random(vm.MAP_SHAPE, dtype=np.float32)
    assert np.array_equal(pp.gaussian_on_support(values, 3.0),
                          ndimage.gaussian_filter(values, sigma=3.0))
    expected = ndimage.binary_dilation(mask, iterations=2) if mask.any() else mask
    assert np.array_equal(pp.obstacle_mask(mask, 2), expected)


@pytest.mark.parametrize("target", ["one voxel", "a ball at a corner", "scattered in a box",
                                    "a slab (scipy's path)"])
def test_distance_to_the_target_equals_scipys_transform(target):
    from scipy import ndimage

    rng = np.random.default_rng(3)
    mask = np.zeros(vm.MAP_SHAPE, dtype=bool)
    if target == "one voxel":
        mask[40, 61, 7] = True
    elif target == "a ball at a corner":
        mask = vm.set_voxel_by_radius(vm.empty_map("affordance"), (99, 0, 98), 3, 1.0) > 0
    elif target == "scattered in a box":
        mask[20:31, 50:58, 10:22] = rng.random((11, 8, 12)) < 0.2
    else:
        mask[:, :, 30:33] = True      # more than SMALL_TARGET_BOX voxels in its box
    assert np.array_equal(pp.distance_to_target(mask),
                          ndimage.distance_transform_edt(~mask).astype(np.float32))
