"""Request/reply messages of the sim service (``steerposer/sim/{reset,observe,execute}``).

The planner, the CLI and the benchmarks use these models without importing the sim's
internals. Coordinates are metres in the world frame of the simulation: the table top is
the plane z = ``table.top_z`` and the robot's base stands on it at ``robot_base``;
+x points away from the robot, +z up. Orientations are quaternions ``(x, y, z, w)``.

Occupancy is given as indices into :class:`WorkspaceGrid`, whose bounds travel with every
reply, so a consumer maps voxels to metres with :meth:`WorkspaceGrid.voxel_to_world`
and never has to guess the grid the sim used.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Literal

from pydantic import Field, field_validator, model_validator

from schemas.events import (
    DEFAULT_ROBOT,
    ROBOT_ID_PATTERN,
    EpisodeId,
    StrictModel,
    UserId,
    Waypoint,
)

#: Every robot's keys are under ``steerposer/robots/<robot id>/`` (the id is
#: ``STEERPOSER_ROBOT_ID``): its sim (or a real robot, docs/robot.md) serves
#: ``.../sim/{reset,observe,execute,close_episode}``.
ROBOTS_PREFIX = "steerposer/robots"
SIM_OPERATIONS = ("reset", "observe", "execute", "close_episode")


@dataclass(frozen=True)
class SimKeys:
    """The request/reply keys of one robot's sim (served by ``python -m services.sim``)."""

    robot_id: str

    def key(self, operation: str) -> str:
        if operation not in SIM_OPERATIONS:
            raise ValueError(f"unknown sim operation {operation!r}")
        return f"{ROBOTS_PREFIX}/{self.robot_id}/sim/{operation}"

    @property
    def reset(self) -> str:
        return self.key("reset")

    @property
    def observe(self) -> str:
        return self.key("observe")

    @property
    def execute(self) -> str:
        return self.key("execute")

    @property
    def close_episode(self) -> str:
        """Finish an episode's recording (the planner calls it before it closes the episode)."""
        return self.key("close_episode")


def sim_keys(robot_id: str = DEFAULT_ROBOT) -> SimKeys:
    if not re.match(ROBOT_ID_PATTERN, robot_id):
        raise ValueError(f"robot id {robot_id!r}: lowercase letters, digits and '-', 1..32")
    return SimKeys(robot_id)


#: The default robot's (r1) keys: a stack with one robot, tests, benchmarks.
RESET_KEY = sim_keys().reset
OBSERVE_KEY = sim_keys().observe
EXECUTE_KEY = sim_keys().execute
CLOSE_EPISODE_KEY = sim_keys().close_episode


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Voxel = tuple[int, int, int]

#: Names that ``observe`` accepts besides the scene's objects.
GRIPPER = "gripper"
TABLE = "table"
RESERVED_NAMES = (GRIPPER, TABLE)

#: Why a trajectory was not completed (``ExecuteReply.failure``).
Failure = Literal["unreachable", "collision", "timeout"]

OBJECT_NAME_PATTERN = r"^[a-z][a-z0-9_]{0,63}$"


class WorkspaceGrid(StrictModel):
    """The voxel grid of the workspace: ``voxels`` cells per axis between the bounds.

    Voxel ``(i, j, k)`` covers ``bounds_min + (i, j, k) * voxel_size`` up to the next
    cell; its centre is :meth:`voxel_to_world`.
    """

    bounds_min: Vec3
    bounds_max: Vec3
    voxels: tuple[int, int, int] = (100, 100, 100)

    @model_validator(mode="after")
    def _bounds_are_a_box(self) -> WorkspaceGrid:
        for axis, (lo, hi, n) in enumerate(zip(self.bounds_min, self.bounds_max, self.voxels)):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(f"axis {axis}: bounds_max must be finite and above bounds_min")
            if not 1 <= n <= 1000:
                raise ValueError(f"axis {axis}: voxels must be between 1 and 1000, got {n}")
        return self

    @property
    def voxel_size(self) -> Vec3:
        return tuple((hi - lo) / n for lo, hi, n in  # type: ignore[return-value]
                     zip(self.bounds_min, self.bounds_max, self.voxels))

    def world_to_voxel(self, point: Vec3) -> Voxel:
        """The cell holding ``point``, clipped into the grid."""
        return tuple(  # type: ignore[return-value]
            min(n - 1, max(0, int(math.floor((x - lo) / s))))
            for x, lo, s, n in zip(point, self.bounds_min, self.voxel_size, self.voxels))

    def voxel_to_world(self, voxel: Voxel) -> Vec3:
        """The centre of cell ``voxel`` in metres."""
        return tuple(lo + (i + 0.5) * s  # type: ignore[return-value]
                     for i, lo, s in zip(voxel, self.bounds_min, self.voxel_size))


class SceneObject(StrictModel):
    """What the planner may know about an object without looking: its label and attributes."""

    name: str = Field(pattern=OBJECT_NAME_PATTERN)
    shape: Literal["box", "cylinder", "sphere", "capsule"]
    #: Extents of the object's own bounding box (x, y, z) in metres, before its yaw.
    size: Vec3
    colour: tuple[float, float, float, float]
    mass: float
    #: Free-form attributes from the scene file (healthiness, sharpness, material ...).
    attributes: dict[str, float | int | bool | str] = Field(default_factory=dict)
    #: An open box things can be dropped into (fixed to the table, not graspable).
    receptacle: bool = False
    #: Fixed to the table (mass 0 in the physics): receptacles, furniture.
    fixed: bool = False


TaskKind = Literal["grasp", "put_into"]


class SceneTask(StrictModel):
    """What a request in a scene is about, from its scene file (``"task"``).

    - ``grasp``: bring the user one object; the decision chooses among the graspable
      objects whose ``requires`` attribute (a boolean, e.g. ``can_open``) is true.
    - ``put_into``: put ``movable`` into one of the scene's receptacles; the decision
      chooses the receptacle.

    ``concept`` is the attribute (0..1) every option carries: the concept the choice is
    about, and the only one a user's alpha steers here.
    """

    kind: TaskKind = "grasp"
    concept: str = Field(pattern=r"^[a-z][a-z0-9_]{0,63}$")
    requires: str | None = Field(default=None, pattern=r"^[a-z][a-z0-9_]{0,63}$")
    movable: str | None = Field(default=None, pattern=OBJECT_NAME_PATTERN)
    #: A request that fits the scene (``steerposer sim scenes`` shows it).
    example: str = Field(default="", max_length=200)


def task_options(task: SceneTask | None, objects: list[SceneObject]) -> list[str]:
    """The names the decision chooses among, in ``objects``' order.

    No task: every object (the snacks scene). ``grasp``: the objects that can be picked
    up (not fixed, not receptacles) and, with ``requires``, only those whose attribute of
    that name is true: a spoon that cannot open the parcel is not an option, however safe.
    ``put_into``: the receptacles.
    """
    if task is None:
        return [o.name for o in objects]
    if task.kind == "put_into":
        return [o.name for o in objects if o.receptacle]
    return [o.name for o in objects if not (o.receptacle or o.fixed)
            and (task.requires is None or o.attributes.get(task.requires) is True)]


class TableInfo(StrictModel):
    top_z: float
    #: The table top's footprint, (x, y) corners.
    footprint_min: tuple[float, float]
    footprint_max: tuple[float, float]


class ResetRequest(StrictModel):
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    #: A scene name: shipped (services/sim/scenes/<name>.json) or the user's
    #: (<data_dir>/scenes/<name>.json). None means the sim's default scene. Over the bus
    #: paths are refused; in process, SimWorld.reset also takes a path or a SceneSpec.
    scene: str | None = Field(default=None, min_length=1, max_length=1024)
    #: Starts this episode's Rerun recording (optional: execute starts it too).
    episode_id: EpisodeId | None = None


class ResetReply(StrictModel):
    scene: str
    seed: int
    episode_id: EpisodeId | None = None
    #: the scene's objects, in its file's order (what code and perception work with)
    objects: list[SceneObject]
    #: the same names in the order to present them to a chooser: a shuffle that depends on
    #: the seed (services/sim/scene.py:listing_order), so no object is always listed first
    listed: list[str] = Field(default_factory=list)
    workspace: WorkspaceGrid
    table: TableInfo
    robot_base: Vec3
    gripper_max_opening: float
    #: The scene file's task (what a request here is about), or None: grasp any object.
    task: SceneTask | None = None


class ObserveRequest(StrictModel):
    #: Object names from the scene, or "gripper" / "table". Unknown names are an error.
    names: list[str] = Field(min_length=1, max_length=64)
    #: Per object, at most this many points go on the wire (a deterministic subsample);
    #: occupancy and bounding boxes use all points seen.
    max_points: int = Field(default=256, ge=0, le=20_000)
    include_occupancy: bool = True
    episode_id: EpisodeId | None = None

    @field_validator("names")
    @classmethod
    def _names_are_strings(cls, names: list[str]) -> list[str]:
        for name in names:
            if not name or len(name) > 128:
                raise ValueError("every name must be 1..128 characters")
        return names


class ObjectObservation(StrictModel):
    """What the cameras saw of one object (VoxPoser's ``detect``)."""

    name: str
    #: Mean of the object's points (metres).
    position: Vec3
    aabb_min: Vec3
    aabb_max: Vec3
    #: Subsampled point cloud (at most ``max_points``).
    points: list[Vec3]
    #: How many points the cameras saw in all (before subsampling).
    n_points: int
    #: Indices of the workspace voxels holding at least one seen point (points outside
    #: the workspace are left out).
    occupancy: list[Voxel] = Field(default_factory=list)
    #: Yaw (rad, about +z) of the horizontal direction across the object's narrowest
    #: seen extent: close a top-down gripper along this direction. None for round shapes
    #: and the table.
    grasp_yaw: float | None = None
    #: An open box things can be dropped into (the scene file's ``receptacle``).
    receptacle: bool = False


class GripperState(StrictModel):
    #: The grasp point between the fingertips (``panda_grasptarget``).
    position: Vec3
    orientation: Quat
    #: Distance between the fingers, metres.
    opening: float
    is_open: bool
    #: The object held between both fingers, if any.
    holding: str | None = None


class ObserveReply(StrictModel):
    objects: list[ObjectObservation]
    gripper: GripperState
    table: TableInfo
    workspace: WorkspaceGrid
    sim_time: float
    #: Wall time spent rendering and segmenting (0 when served from the frame cache).
    perception_seconds: float = 0.0


class ExecuteRequest(StrictModel):
    episode_id: EpisodeId
    user_id: UserId | None = None
    waypoints: list[Waypoint] = Field(min_length=1, max_length=10_000)


class ExecuteReply(StrictModel):
    episode_id: EpisodeId
    completed: bool
    #: The last object held between both fingers during the trajectory.
    grasped_object: str | None = None
    #: Whether that object was raised off the table while held.
    lifted: bool = False
    #: The object held at the end of the trajectory.
    holding: str | None = None
    failure: Failure | None = None
    reason: str | None = None
    waypoints_reached: int = 0
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    #: The executed end-effector path, subsampled (metres).
    ee_path: list[Vec3] = Field(default_factory=list)
    #: The OutcomeRecorded event the service published for this execution.
    outcome_event_id: str | None = None
    #: The object the gripper let go of during this trajectory (after the objects came to
    #: rest), and the receptacle it lies in: None when it lies elsewhere.
    released_object: str | None = None
    placed_in: str | None = None


class CloseEpisodeRequest(StrictModel):
    episode_id: EpisodeId


class CloseEpisodeReply(StrictModel):
    episode_id: EpisodeId
    #: The episode's finished recording (``<episode>.sim.rrd``; it passes ``rerun rrd
    #: verify``), or None when the sim recorded nothing for it (recording off, never seen).
    recording: str | None = None
