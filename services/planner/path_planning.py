"""From value maps to waypoints: cost map, path search, smoothing, map read-out.

The VoxPoser recipe, on a 100³ grid:

1. **cost map** — distance to the affordance target (Euclidean distance transform, so
   the cost falls towards the target from anywhere) plus smoothed avoidance and smoothed
   obstacles (scene occupancy minus the target and the movable, dilated by the gripper's
   size). Smoothing turns a hard "do not touch" voxel set into a cost that grows as the
   path gets close, so the search keeps a margin instead of grazing.
2. **path search** — weighted A* over the 26-neighbourhood from the movable's voxel to the
   nearest target voxel. Step cost is the step length times (1 + avoidance + obstacle
   cost); the heuristic is the distance transform itself (exact in free space, so the
   search runs nearly straight to the target and expands few voxels). Hard obstacles are
   impassable. A* rather than greedy descent because greedy descent stalls in the local
   minima that an obstacle between gripper and target makes.
3. **smoothing** — the voxel staircase is low-pass filtered along its length (endpoints
   kept), then resampled at a fixed spacing.
4. **read-out** — gripper open/closed, rotation and speed at each waypoint come from the
   gripper, rotation and velocity maps at that waypoint's voxel.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from services.planner.value_maps import GRID, MAP_SHAPE, Workspace, empty_map


class PlanningError(RuntimeError):
    """No path: an empty affordance map, a target walled in, or the search budget spent."""


@dataclass(frozen=True)
class PlannerWeights:
    obstacle_weight: float = 4.0
    avoidance_weight: float = 4.0
    #: Gaussian sigma (voxels) that turns obstacles/avoidance into a soft margin.
    smoothing_sigma: float = 3.0
    #: Obstacles grow by this many voxels (about half the gripper's width).
    obstacle_dilation: int = 2
    #: >1 makes A* greedier (fewer expansions, path at most this factor longer).
    heuristic_weight: float = 1.2
    max_expansions: int = 300_000
    #: Waypoint spacing along the smoothed path, voxels.
    waypoint_spacing: float = 4.0
    max_waypoints: int = 60
    #: End-effector speed (m/s) at velocity-map value 1 (the sim's default speed).
    base_speed: float = 0.3


@dataclass
class PlanResult:
    path_voxels: np.ndarray          # (N, 3) float, smoothed, in voxel units
    raw_path: np.ndarray             # (M, 3) int, the A* path
    cost_map: np.ndarray             # (100, 100, 100) float32, for inspection and Rerun
    target_voxels: np.ndarray        # (K, 3) int
    expansions: int
    gripper_open: list[bool] = field(default_factory=list)
    rotations: list[tuple[float, float, float, float]] = field(default_factory=list)
    speeds: list[float] = field(default_factory=list)


def target_mask(affordance: np.ndarray) -> np.ndarray:
    """Voxels at (near) the affordance map's maximum: where the movable should end."""
    peak = float(affordance.max())
    if peak <= 0:
        raise PlanningError("the affordance map is empty: no voxel says where to go")
    return affordance >= 0.5 * peak


#: scipy's default ``truncate`` for gaussian_filter: the kernel reaches this many sigmas.
_GAUSSIAN_TRUNCATE = 4.0


def _support_box(values: np.ndarray, margin: int) -> tuple[slice, ...] | None:
    """The nonzero voxels' bounding box grown by ``margin`` (clipped to the grid); None
    when every voxel is zero."""
    box = []
    for axis in range(values.ndim):
        others = tuple(a for a in range(values.ndim) if a != axis)
        hits = np.flatnonzero(values.any(axis=others))
        if hits.size == 0:
            return None
        box.append(slice(max(0, int(hits[0]) - margin),
                         min(values.shape[axis], int(hits[-1]) + 1 + margin)))
    return tuple(box)


def gaussian_on_support(values: np.ndarray, sigma: float) -> np.ndarray:
    """``ndimage.gaussian_filter(values, sigma)``, computed only around the nonzero voxels.

    A scene's obstacles fill a few percent of the grid, and the filter is zero beyond the
    kernel's reach of them, so filtering their bounding box grown by that reach gives
    the same numbers, bit for bit, for a fraction of the work: the box's margin is all
    zeros, so what its edges mirror in is zeros too, as beyond them in the whole grid.
    """
    radius = int(_GAUSSIAN_TRUNCATE * float(sigma) + 0.5)
    box = _support_box(values, radius)
    out = np.zeros_like(values)
    if box is not None:
        out[box] = ndimage.gaussian_filter(values[box], sigma=sigma,
                                           truncate=_GAUSSIAN_TRUNCATE)
    return out


#: Targets whose bounding box holds more voxels than this get scipy's distance transform;
#: smaller ones (a grasp point, a ball at a bin's centre) the separable one below.
SMALL_TARGET_BOX = 4096


def distance_to_target(target: np.ndarray) -> np.ndarray:
    """Euclidean distance (voxels) from every voxel to the nearest ``target`` voxel, float32:
    ``ndimage.distance_transform_edt(~target)`` with the same numbers, bit for bit.

    An affordance's target is usually a few voxels, and the squared distance separates by
    axis: the nearest target voxel along z within each of the target's (x, y) columns,
    then along y over its rows, then along x over the whole grid, each a minimum over
    the target box's few planes instead of a pass over the grid per axis. The squared
    distances are integers (exact), and the square root is taken in float64, as scipy
    does, before the float32 the cost map keeps.
    """
    where = np.nonzero(target)
    if where[0].size == 0:
        raise PlanningError("the affordance map is empty: no voxel says where to go")
    lo = [int(a.min()) for a in where]
    hi = [int(a.max()) + 1 for a in where]
    if math.prod(h - low for low, h in zip(lo, hi)) > SMALL_TARGET_BOX:
        return ndimage.distance_transform_edt(~target).astype(np.float32)
    nx, ny, nz = target.shape
    far = np.int32(3 * max(target.shape) ** 2 + 1)   # above any squared distance in the grid
    box = target[lo[0]:hi[0], lo[1]:hi[1], :]
    axis = np.arange(nz, dtype=np.int32)
    # along z: per (x, y) column of the box, squared distance to its nearest target voxel
    column = np.full((hi[0] - lo[0], hi[1] - lo[1], nz), far, dtype=np.int32)
    for k in range(lo[2], hi[2]):
        np.minimum(column, np.where(box[:, :, k, None], (axis - k) ** 2, far), out=column)
    # along y: per x-plane of the box, over every y
    axis = np.arange(ny, dtype=np.int32)
    plane = np.full((hi[0] - lo[0], ny, nz), far, dtype=np.int32)
    for j in range(hi[1] - lo[1]):
        np.minimum(plane, column[:, j, None, :] + ((axis - (lo[1] + j)) ** 2)[None, :, None],
                   out=plane)
    # along x: the whole grid
    axis = np.arange(nx, dtype=np.int32)
    squared = np.full(target.shape, far, dtype=np.int32)
    for i in range(hi[0] - lo[0]):
        np.minimum(squared, plane[i][None, :, :] + ((axis - (lo[0] + i)) ** 2)[:, None, None],
                   out=squared)
    return np.sqrt(squared.astype(np.float64)).astype(np.float32)


def obstacle_mask(occupancy: np.ndarray | None, dilation: int) -> np.ndarray:
    if occupancy is None:
        return np.zeros(MAP_SHAPE, dtype=bool)
    mask = occupancy.astype(bool)
    if dilation > 0 and (box := _support_box(mask, dilation)) is not None:
        # the dilation reaches `dilation` voxels: the grown box holds all of it
        grown = np.zeros_like(mask)
        grown[box] = ndimage.binary_dilation(mask[box], iterations=dilation)
        mask = grown
    return mask


def _soft(mask_or_values: np.ndarray, sigma: float) -> np.ndarray:
    values = mask_or_values.astype(np.float32)
    if not values.any():
        return values
    smooth = gaussian_on_support(values, sigma) if sigma > 0 else values
    peak = float(smooth.max())
    return smooth / peak if peak > 0 else smooth


def build_cost_map(affordance: np.ndarray, avoidance: np.ndarray | None,
                   obstacles: np.ndarray, weights: PlannerWeights):
    """(cost map normalised to [0, 1], per-voxel step penalty, distance-to-target, target mask)."""
    target = target_mask(affordance)
    distance = distance_to_target(target)
    avoid = (_soft(np.clip(avoidance, 0, None), weights.smoothing_sigma)
             if avoidance is not None else np.zeros(MAP_SHAPE, np.float32))
    obstacle = _soft(obstacles, weights.smoothing_sigma)
    penalty = weights.avoidance_weight * avoid + weights.obstacle_weight * obstacle
    penalty[target] = 0.0
    far = float(distance.max()) or 1.0
    cost = distance / far + penalty
    cost /= float(cost.max()) or 1.0
    return cost.astype(np.float32), penalty.astype(np.float32), distance, target


_OFFSETS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
            if (dx, dy, dz) != (0, 0, 0)]


def astar(start, penalty: np.ndarray, heuristic: np.ndarray, target: np.ndarray,
          blocked: np.ndarray, weights: PlannerWeights) -> tuple[np.ndarray, int]:
    """Weighted A* on the grid; returns the voxel path (start..target) and expansions."""
    n = GRID
    # Pad by one voxel of "blocked" so neighbours never leave the grid: flat-index
    # arithmetic with no bounds checks keeps the inner loop short.
    p = n + 2
    pad_blocked = np.ones((p, p, p), dtype=bool)
    pad_blocked[1:-1, 1:-1, 1:-1] = blocked
    pad_target = np.zeros((p, p, p), dtype=bool)
    pad_target[1:-1, 1:-1, 1:-1] = target
    pad_pen = np.zeros((p, p, p), dtype=np.float64)
    pad_pen[1:-1, 1:-1, 1:-1] = penalty
    pad_h = np.zeros((p, p, p), dtype=np.float64)
    pad_h[1:-1, 1:-1, 1:-1] = heuristic * weights.heuristic_weight
    blocked_f, target_f = pad_blocked.ravel(), pad_target.ravel()
    pen_f, h_f = pad_pen.ravel(), pad_h.ravel()

    def flat(v):
        return ((v[0] + 1) * p + (v[1] + 1)) * p + (v[2] + 1)

    steps = [((dx * p + dy) * p + dz, math.sqrt(dx * dx + dy * dy + dz * dz)) for dx, dy, dz in _OFFSETS]
    s = flat(start)
    blocked_f[s] = False  # the movable starts where it is, even inside a margin
    g = {s: 0.0}
    parent = {s: -1}
    frontier = [(h_f[s], -0.0, s)]
    closed = set()
    expansions = 0
    goal = -1
    while frontier:
        _, neg_g, here = heapq.heappop(frontier)  # ties go to the deeper voxel
        g_here = -neg_g
        if here in closed:
            continue
        if target_f[here]:
            goal = here
            break
        closed.add(here)
        expansions += 1
        if expansions > weights.max_expansions:
            raise PlanningError(f"path search gave up after {weights.max_expansions} expansions")
        for offset, length in steps:
            there = here + offset
            # Closed voxels stay closed: with a weighted heuristic, re-opening them could
            # re-parent a voxel onto its own descendant (a cycle in the parent chain).
            if there in closed or (blocked_f[there] and not target_f[there]):
                continue
            cost = g_here + length * (1.0 + pen_f[there])
            if cost < g.get(there, math.inf):
                g[there] = cost
                parent[there] = here
                heapq.heappush(frontier, (cost + h_f[there], -cost, there))
    if goal < 0:
        raise PlanningError("no path from the movable to the target (walled in by obstacles)")
    path = []
    node = goal
    while node >= 0:
        path.append(node)
        node = parent[node]
        if len(path) > len(parent):  # pragma: no cover - guards the invariant above
            raise PlanningError("internal error: cycle in the path search's parent chain")
    path.reverse()
    idx = np.array(np.unravel_index(path, (p, p, p))).T - 1
    return idx.astype(int), expansions


def smooth_path(raw: np.ndarray, spacing: float, max_points: int, sigma: float = 2.0) -> np.ndarray:
    """Low-pass filter the staircase, keep both ends, resample every ``spacing`` voxels."""
    pts = raw.astype(float)
    if len(pts) <= 2:
        return pts
    smooth = ndimage.gaussian_filter1d(pts, sigma=sigma, axis=0, mode="nearest")
    smooth[0], smooth[-1] = pts[0], pts[-1]
    seg = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(arc[-1])
    count = int(min(max_points, max(2, math.ceil(total / spacing) + 1)))
    at = np.linspace(0.0, total, count)
    out = np.stack([np.interp(at, arc, smooth[:, k]) for k in range(3)], axis=1)
    out[-1] = pts[-1]
    return out


def plan(start_voxel, maps: dict[str, np.ndarray], occupancy: np.ndarray | None,
         weights: PlannerWeights | None = None) -> PlanResult:
    """Plan from ``start_voxel`` using the value maps; ``occupancy`` is what to keep clear of.

    ``maps`` must hold "affordance"; "avoidance", "gripper", "rotation", "velocity" are
    optional (their neutral values apply). ``occupancy`` should already exclude the
    target object and whatever the movable carries.
    """
    weights = weights or PlannerWeights()
    if "affordance" not in maps:
        raise PlanningError("planning needs an affordance map")
    start = tuple(int(np.clip(round(float(c)), 0, GRID - 1)) for c in start_voxel)
    obstacles = obstacle_mask(occupancy, weights.obstacle_dilation)
    cost, penalty, distance, target = build_cost_map(maps["affordance"], maps.get("avoidance"),
                                                     obstacles, weights)
    blocked = obstacles & ~target
    blocked[start] = False
    # A walled-in target would make A* visit every free voxel before giving up; one
    # connected-components pass (about 50 ms) answers "reachable at all?" first.
    labels, _ = ndimage.label(~blocked, structure=np.ones((3, 3, 3), bool))
    if not np.any(target & (labels == labels[start])):
        raise PlanningError("no path from the movable to the target (walled in by obstacles)")
    raw, expansions = astar(start, penalty, distance, target, blocked, weights)
    path = smooth_path(raw, weights.waypoint_spacing, weights.max_waypoints)
    result = PlanResult(path_voxels=path, raw_path=raw, cost_map=cost,
                        target_voxels=np.argwhere(target), expansions=expansions)
    gripper = maps.get("gripper", empty_map("gripper"))
    rotation = maps.get("rotation")
    velocity = maps.get("velocity", empty_map("velocity"))
    for point in path:
        i, j, k = (int(np.clip(round(c), 0, GRID - 1)) for c in point)
        result.gripper_open.append(bool(gripper[i, j, k] >= 0.5))
        if rotation is not None:
            q = rotation[i, j, k].astype(float)
            norm = float(np.linalg.norm(q))
            q = q / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0, 0.0])
            result.rotations.append((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
        else:
            result.rotations.append((1.0, 0.0, 0.0, 0.0))
        result.speeds.append(float(np.clip(velocity[i, j, k] * weights.base_speed, 0.02, 1.0)))
    return result


def to_world_waypoints(result: PlanResult, workspace: Workspace):
    """PlanResult -> list of schemas.events.Waypoint (metres, xyzw, gripper, speed)."""
    from schemas.events import Waypoint

    world = workspace.to_world(result.path_voxels)
    return [Waypoint(position=tuple(float(v) for v in pos), orientation=rot,
                     gripper_open=is_open, speed=speed)
            for pos, rot, is_open, speed in zip(world, result.rotations, result.gripper_open,
                                                result.speeds)]
