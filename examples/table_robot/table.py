"""The scripted table: it knows where its objects are and answers the robot contract.

No physics and no cameras. A reset places the scene file's objects (rejection sampling
from the seed); observe describes each object's box as a synthetic point cloud, box and
voxels; execute moves the grasp point from waypoint to waypoint, and closing the gripper
with the grasp point inside an object's box (plus ``grasp_tolerance``) grasps it, if
the object fits between the fingers. A held object moves with the gripper; opening
the gripper puts it down on the table. Nothing collides.

Errors are :class:`~spine.errors.ServiceError` (code + message), the bus's error reply.
"""
from __future__ import annotations

import json
import math
import random
import re
from dataclasses import dataclass

import numpy as np

from examples.table_robot.settings import TableRobotSettings
from schemas.events import Waypoint
from schemas.sim import (
    GRIPPER,
    TABLE,
    ExecuteReply,
    GripperState,
    ObjectObservation,
    ObserveReply,
    ResetReply,
    SceneObject,
    TableInfo,
    WorkspaceGrid,
)
from spine.errors import ServiceError

GRID = 100                       # the planner's value maps are 100 voxels per axis
LIFT_HEIGHT = 0.03               # "lifted": the held object rose this far (m)
GRIPPER_SECONDS = 0.6            # reported time of one open/close
TABLE_INFO = TableInfo(top_z=0.0, footprint_min=(-0.15, -0.6), footprint_max=(1.05, 0.6))
SCENE_NAME = re.compile(r"^[a-z0-9][a-z0-9_\-]{0,63}$")
DOWN = (1.0, 0.0, 0.0, 0.0)


@dataclass
class _Object:
    spec: SceneObject
    centre: np.ndarray           # metres, the box's centre
    yaw: float

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c, s, 0.0]), np.array([-s, c, 0.0])

    def corners(self) -> np.ndarray:
        ax, ay = self.axes()
        sx, sy, sz = (v / 2 for v in self.spec.size)
        return np.array([self.centre + i * sx * ax + j * sy * ay + np.array([0, 0, k * sz])
                         for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])

    def contains(self, point: np.ndarray, grow: float = 0.0) -> bool:
        ax, ay = self.axes()
        d = point - self.centre
        half = np.asarray(self.spec.size) / 2 + grow
        return bool(abs(d @ ax) <= half[0] and abs(d @ ay) <= half[1] and abs(d[2]) <= half[2])

    def width_along(self, direction: np.ndarray) -> float:
        if self.spec.shape != "box":        # round footprints: the diameter
            return float(self.spec.size[0])
        ax, ay = self.axes()
        sx, sy = self.spec.size[:2]
        return float(abs(direction @ ax) * sx + abs(direction @ ay) * sy)

    def surface_points(self, per_side: int = 7) -> np.ndarray:
        """A grid on the five faces a camera above the table could see (not the bottom)."""
        ax, ay = self.axes()
        half = np.asarray(self.spec.size) / 2
        g = np.linspace(-1.0, 1.0, per_side)
        u, v = (a.ravel() for a in np.meshgrid(g, g))
        one = np.ones_like(u)
        local = np.concatenate([np.stack([u, v, one], 1),                       # top
                                np.stack([one, u, v], 1), np.stack([-one, u, v], 1),
                                np.stack([u, one, v], 1), np.stack([u, -one, v], 1)])
        local = np.unique(local, axis=0) * half
        return self.centre + local[:, :1] * ax + local[:, 1:2] * ay + local[:, 2:] * [0, 0, 1]


class ScriptedTable:
    def __init__(self, settings: TableRobotSettings | None = None):
        self.settings = settings or TableRobotSettings()
        self.workspace = WorkspaceGrid(bounds_min=self.settings.workspace_min,
                                       bounds_max=self.settings.workspace_max,
                                       voxels=(GRID, GRID, GRID))
        self.scene, self.seed, self.episode_id = "", 0, None
        self.objects: dict[str, _Object] = {}
        self.listed: list[str] = []
        self.gripper = np.asarray(self.settings.home, dtype=float)
        self.orientation, self.is_open = DOWN, True
        self.holding: str | None = None
        self._grip_offset = np.zeros(3)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int = 0, scene: str | None = None,
              episode_id: str | None = None) -> ResetReply:
        name = scene or self.settings.default_scene
        path = self.settings.scenes_dir / f"{name}.json"
        if not SCENE_NAME.match(name) or not path.is_file():
            known = sorted(p.stem for p in self.settings.scenes_dir.glob("*.json"))
            raise ServiceError("invalid_scene", f"no scene {name!r}; known: {known}")
        data = json.loads(path.read_text(encoding="utf-8"))
        specs = [SceneObject(**{k: o[k] for k in ("name", "shape", "size", "colour", "mass")},
                             attributes=o.get("attributes", {})) for o in data["objects"]]
        region, rng = data["placement"], random.Random(seed)
        self.objects = {}
        for spec in specs:
            radius = math.hypot(spec.size[0], spec.size[1]) / 2
            for _ in range(2000):
                x, y = rng.uniform(*region["x"]), rng.uniform(*region["y"])
                if all(math.hypot(x - o.centre[0], y - o.centre[1])
                       >= radius + math.hypot(*o.spec.size[:2]) / 2 + region.get("min_gap", 0.0)
                       for o in self.objects.values()):
                    break
            else:
                raise ServiceError("invalid_scene", f"no room for {spec.name!r} (seed {seed})")
            self.objects[spec.name] = _Object(spec, np.array([x, y, spec.size[2] / 2]),
                                              rng.uniform(*region["yaw"]))
        self.listed = [s.name for s in specs]
        random.Random(f"{name}:{seed}").shuffle(self.listed)    # no object always first
        self.scene, self.seed, self.episode_id = name, seed, episode_id
        self.gripper = np.asarray(self.settings.home, dtype=float)
        self.orientation, self.is_open, self.holding = DOWN, True, None
        return ResetReply(scene=name, seed=seed, episode_id=episode_id, objects=specs,
                          listed=list(self.listed), workspace=self.workspace, table=TABLE_INFO,
                          robot_base=(0.0, 0.0, 0.0),
                          gripper_max_opening=self.settings.gripper_max_opening)

    # ------------------------------------------------------------------ observe
    def observe(self, names: list[str], max_points: int = 256, include_occupancy: bool = True,
                episode_id: str | None = None) -> ObserveReply:
        unknown = [n for n in names if n not in self.objects and n not in (GRIPPER, TABLE)]
        if unknown:
            raise ServiceError("unknown_object", f"not on the table: {unknown}; "
                               f"objects: {sorted(self.objects)}, or gripper / table")
        return ObserveReply(objects=[self._observation(n, max_points, include_occupancy)
                                     for n in names],
                            gripper=GripperState(position=_vec(self.gripper),
                                                 orientation=self.orientation,
                                                 opening=self.settings.gripper_max_opening
                                                 if self.is_open else 0.0,
                                                 is_open=self.is_open, holding=self.holding),
                            table=TABLE_INFO, workspace=self.workspace, sim_time=0.0)

    def _observation(self, name: str, max_points: int, occupancy: bool) -> ObjectObservation:
        if name == GRIPPER:      # known from the arm's kinematics, no points
            lo, hi = self.gripper + (-0.035, -0.105, -0.012), self.gripper + (0.035, 0.105, 0.135)
            return ObjectObservation(name=name, position=_vec(self.gripper), aabb_min=_vec(lo),
                                     aabb_max=_vec(hi), points=[], n_points=0)
        if name == TABLE:
            g = np.linspace(0, 1, 30)
            fx, fy = np.meshgrid(g, g)
            lo, hi = np.asarray(TABLE_INFO.footprint_min), np.asarray(TABLE_INFO.footprint_max)
            xy = lo + np.stack([fx.ravel(), fy.ravel()], 1) * (hi - lo)
            points = np.column_stack([xy, np.zeros(len(xy))])
            voxels = {(i, j, 0) for i in range(GRID) for j in range(GRID)} if occupancy else set()
            yaw = None
        else:
            obj = self.objects[name]
            points = obj.surface_points()
            voxels = self._filled_voxels(obj) if occupancy else set()
            sx, sy = obj.spec.size[:2]
            yaw = None                       # the long side's direction, as the sim's is
            if obj.spec.shape == "box" and max(sx, sy) >= 1.25 * min(sx, sy):
                yaw = _wrap(obj.yaw if sx >= sy else obj.yaw + math.pi / 2)
        step = max(1, math.ceil(len(points) / max_points)) if max_points else len(points)
        wire = points[::step][:max_points] if max_points else points[:0]
        return ObjectObservation(
            name=name, position=_vec(points.mean(axis=0)), aabb_min=_vec(points.min(axis=0)),
            aabb_max=_vec(points.max(axis=0)), points=[_vec(p, 4) for p in wire],
            n_points=len(points), occupancy=sorted(voxels), grasp_yaw=yaw)

    def _filled_voxels(self, obj: _Object) -> set[tuple[int, int, int]]:
        corners = obj.corners()
        lo = self.workspace.world_to_voxel(_vec(corners.min(axis=0)))
        hi = self.workspace.world_to_voxel(_vec(corners.max(axis=0)))
        cells = {self.workspace.world_to_voxel(_vec(obj.centre))}
        for i in range(lo[0], hi[0] + 1):
            for j in range(lo[1], hi[1] + 1):
                for k in range(lo[2], hi[2] + 1):
                    if obj.contains(np.asarray(self.workspace.voxel_to_world((i, j, k)))):
                        cells.add((i, j, k))
        return cells

    # ------------------------------------------------------------------ execute
    def execute(self, waypoints: list[Waypoint], episode_id: str | None = None) -> ExecuteReply:
        episode_id = episode_id or self.episode_id or "ep-none"
        for i, wp in enumerate(waypoints):    # an error refuses the whole trajectory
            numbers = [*wp.position, *wp.orientation, *([wp.speed] if wp.speed else [])]
            if not all(math.isfinite(v) for v in numbers):
                raise ServiceError("invalid_waypoint", f"waypoint {i} has a non-finite number")
            if math.hypot(*wp.orientation) < 1e-6:
                raise ServiceError("invalid_waypoint", f"waypoint {i} has a zero quaternion")
        for i, wp in enumerate(waypoints):    # an outcome: refused before moving
            p = np.asarray(wp.position)
            if p[2] < TABLE_INFO.top_z - 0.005 or np.linalg.norm(p) > self.settings.reach:
                return ExecuteReply(episode_id=episode_id, completed=False, holding=self.holding,
                                    grasped_object=self.holding, failure="unreachable",
                                    reason=f"waypoint {i} at {_vec(p, 3)} is below the table "
                                           f"or over {self.settings.reach} m from the base")
        grasped, lifted, seconds, path = self.holding, False, 0.0, [_vec(self.gripper, 4)]
        for wp in waypoints:
            target = np.asarray(wp.position, dtype=float)
            speed = wp.speed or self.settings.default_speed
            seconds += float(np.linalg.norm(target - self.gripper)) / speed
            self.gripper, self.orientation = target, tuple(wp.orientation)
            path.append(_vec(target, 4))
            if self.holding:
                held = self.objects[self.holding]
                held.centre = self.gripper + self._grip_offset
                lifted = lifted or held.centre[2] >= held.spec.size[2] / 2 + LIFT_HEIGHT
            if wp.gripper_open != self.is_open:
                seconds += GRIPPER_SECONDS
                self.is_open = wp.gripper_open
                if self.is_open:
                    self._release()
                elif (name := self._graspable()) is not None:
                    self.holding, grasped = name, name
                    self._grip_offset = self.objects[name].centre - self.gripper
        return ExecuteReply(episode_id=episode_id, completed=True, grasped_object=grasped,
                            lifted=lifted, holding=self.holding,
                            waypoints_reached=len(waypoints), sim_seconds=round(seconds, 4),
                            ee_path=path[:: max(1, len(path) // 200)])

    def _graspable(self) -> str | None:
        """The object the closing fingers end up around, if it fits between them."""
        x, y, z, w = self.orientation             # the fingers close along the hand's y axis
        closing = np.array([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)])
        closing[2] = 0.0
        closing /= np.linalg.norm(closing) or 1.0
        inside = [o for o in self.objects.values()
                  if o.contains(self.gripper, self.settings.grasp_tolerance)
                  and o.width_along(closing) <= self.settings.gripper_max_opening]
        inside.sort(key=lambda o: float(np.linalg.norm((o.centre - self.gripper)[:2])))
        return inside[0].spec.name if inside else None

    def _release(self) -> None:
        if self.holding:
            held = self.objects[self.holding]
            held.centre = np.array([held.centre[0], held.centre[1], held.spec.size[2] / 2])
            self.holding = None


def _vec(values, digits: int | None = None) -> tuple[float, float, float]:
    return tuple(float(v) if digits is None else round(float(v), digits)  # type: ignore
                 for v in values)


def _wrap(yaw: float) -> float:
    """Into (-pi/2, pi/2]: a long axis has no front."""
    while yaw <= -math.pi / 2:
        yaw += math.pi
    while yaw > math.pi / 2:
        yaw -= math.pi
    return yaw
