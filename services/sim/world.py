"""The simulated tabletop: scene, perception and trajectory execution, in process.

:class:`SimWorld` is the sim's whole behaviour without the bus: ``reset`` builds a scene
from a seed, ``observe`` answers VoxPoser-style detections from the cameras, ``execute``
follows end-effector waypoints with IK and position control. The service
(``services/sim/service.py``) only puts it behind Zenoh keys; the planner's tests may use
it directly.

World frame: the table top is z = 0, the robot base stands on it at the origin, +x points
away from the robot over the table.

Errors are :class:`SimError` subclasses with a ``code`` the service turns into an error
reply. A trajectory that cannot or could not be followed is *not* an error: it is an
outcome with ``completed=False`` and ``failure`` in {unreachable, collision, timeout}.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import pybullet as pb
import pybullet_data

from schemas.events import Waypoint
from schemas.sim import (
    GRIPPER,
    TABLE,
    ExecuteReply,
    GripperState,
    ObjectObservation,
    ObserveReply,
    ResetReply,
    TableInfo,
    WorkspaceGrid,
)
from services.sim import perception as perc
from services.sim.robot import (
    FINGER_LINKS,
    HAND_LINK,
    KinematicShadow,
    Panda,
    quat_angle,
)
from services.sim.scene import (
    GRIPPER_MAX_OPENING,
    RECEPTACLE_WALL,
    ObjectSpec,
    SceneSpec,
    listing_order,
    load_scene,
    receptacle_slabs,
    sample_placements,
)
from services.sim.settings import SimSettings

TABLE_SIZE = (1.2, 1.2)          # x, y extents of the table top (m)
TABLE_CENTRE_XY = (0.45, 0.0)
TABLE_THICKNESS = 0.05
ROBOT_BASE = (0.0, 0.0, 0.0)     # standing on the table top
#: A waypoint is reachable when IK lands the grasp point this close (m / rad).
REACH_POSITION_TOLERANCE = 0.01
REACH_ORIENTATION_TOLERANCE = math.radians(8.0)
#: Waypoints may go at most this far below the table top (fingertips pressing down).
BELOW_TABLE_MARGIN = 0.005
#: A waypoint counts as arrived when the grasp point is this close: the last one and
#: those where the gripper opens or closes; the others are passed through at 2 cm, so a
#: dense planned path does not stop at every voxel.
ARRIVAL_TOLERANCE = 0.006
PASS_TOLERANCE = 0.02
#: Time allowed, after the interpolated motion ends, to arrive before giving up (timeout).
SETTLE_SECONDS = 1.5
GRIPPER_SECONDS = 0.6
ANGULAR_SPEED = 2.0              # rad/s for orientation changes
MAX_SPEED = 1.0                  # m/s cap on any waypoint's speed
CONTROL_EVERY = 4                # physics steps per controller tick (60 Hz at 240 Hz)
#: IK refinements per controller tick while moving. One is enough: each tick is seeded
#: with the last tick's answer, so tracking converges over ticks (and IK is half the
#: cost of a tick). 80/80 grasps either way; 1 costs 40 % less CPU than 3.
TRACKING_IK_ITERATIONS = 1
#: PyBullet's default; 100 bought nothing in grasp success and cost ~20 % more CPU.
SOLVER_ITERATIONS = 50
#: An object counts as lifted when its centre is this far above where it rested.
LIFT_HEIGHT = 0.03
#: Contact forces (N) above which a touch of the hand or fingers counts as a collision.
HAND_FORCE_LIMIT = 20.0
FINGER_TABLE_FORCE_LIMIT = 40.0
PATH_POINTS_ON_WIRE = 200
#: After the gripper lets go of an object, the world runs on until it is at rest (slower
#: than this, m/s) or this much simulated time has passed, before saying where it lies.
REST_SPEED = 0.01
REST_SECONDS = 2.0


class SimError(Exception):
    """A request the sim refuses; ``code`` is the service's error code."""

    code = "sim_error"

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class UnknownObject(SimError):
    code = "unknown_object"


class NotVisible(SimError):
    code = "not_visible"


class InvalidWaypoint(SimError):
    code = "invalid_waypoint"


class NoScene(SimError):
    code = "no_scene"


class InvalidScene(SimError):
    code = "invalid_scene"


class InvalidSeed(SimError):
    code = "invalid_seed"


@dataclass
class _SimObject:
    spec: ObjectSpec
    body: int
    rest_z: float


class _Target(NamedTuple):
    """A checked waypoint: where the grasp point goes (m), its unit quaternion, the
    gripper, and the speed (m/s, capped)."""

    position: np.ndarray
    orientation: np.ndarray
    gripper_open: bool
    speed: float


@dataclass
class _Execution:
    """One execute call as it runs: when it started on the sim clock, where it is
    recorded (None: not recorded), and what happened to objects (for the reply)."""

    start_time: float
    recorder: Any = None
    grasped: str | None = None
    lifted: bool = False
    #: the object the gripper let go of (it was held when an opening began)
    released: str | None = None
    path: list[tuple[float, float, float]] = field(default_factory=list)


class SimWorld:
    """One PyBullet world. Not thread-safe: the service serialises calls."""

    def __init__(self, settings: SimSettings | None = None, recordings=None):
        self.settings = settings or SimSettings()
        self.recordings = recordings  # services.sim.recording.Recordings or None
        mode = pb.GUI if self.settings.gui else pb.DIRECT
        self.client = pb.connect(mode)
        if self.client < 0:
            raise RuntimeError("PyBullet could not connect (GUI needs a display)")
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        s = self.settings
        self.workspace = WorkspaceGrid(bounds_min=s.workspace_min, bounds_max=s.workspace_max,
                                       voxels=(s.voxels, s.voxels, s.voxels))
        self.perception = perc.Perception(self.client, width=s.camera_width,
                                          height=s.camera_height)
        self.dt = 1.0 / s.physics_hz
        self.scene: SceneSpec | None = None
        self.seed: int | None = None
        #: The scene's object names in the order a reset lists them (seed-shuffled).
        self.order: list[str] = []
        self.robot: Panda | None = None
        self.shadow = KinematicShadow(ROBOT_BASE)
        self.objects: dict[str, _SimObject] = {}
        self._by_body: dict[int, str] = {}
        self.table_body = -1
        self.sim_time = 0.0
        self.state_version = 0
        self.episode_id: str | None = None

    # ------------------------------------------------------------------------------
    # reset
    # ------------------------------------------------------------------------------
    def reset(self, seed: int = 0, scene: str | SceneSpec | None = None,
              episode_id: str | None = None) -> ResetReply:
        """A fresh world: the scene's objects at the seed's placements, robot at home.

        Everything is rebuilt from scratch, so a seed always gives the same poses
        whatever ran before. The reply lists the objects in a seed-dependent order
        (:func:`~services.sim.scene.listing_order`); bodies are still created in the scene
        file's order, so the physics of a seed does not depend on the listing.
        """
        if not (isinstance(seed, int) and 0 <= seed <= 2**31 - 1):
            raise InvalidSeed(f"a seed is a whole number in 0..{2**31 - 1}, got {seed!r}")
        if isinstance(scene, SceneSpec):
            spec = scene
        else:
            try:
                spec = load_scene(scene or self.settings.default_scene,
                                  extra_dirs=[self.settings.common.data_dir / "scenes"])
            except ValueError as e:  # SceneError
                raise InvalidScene(str(e)) from None
        try:
            placements = sample_placements(spec, seed)
        except ValueError as e:
            raise InvalidScene(str(e)) from None

        c = self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(self.dt, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, physicsClientId=c)
        if self.settings.gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=c)

        half = [TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2, TABLE_THICKNESS / 2]
        self.table_body = pb.createMultiBody(
            0, pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c),
            pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.5, 0.38, 1],
                                 physicsClientId=c),
            [TABLE_CENTRE_XY[0], TABLE_CENTRE_XY[1], -TABLE_THICKNESS / 2], physicsClientId=c)
        pb.changeDynamics(self.table_body, -1, lateralFriction=0.8, physicsClientId=c)
        self.robot = Panda(c, self.shadow, base_position=ROBOT_BASE)
        if not (self.settings.gui or self.settings.cameras_see_arm):
            self.robot.hide_arm()

        self.objects, self._by_body = {}, {}
        for obj, place in zip(spec.objects, placements):
            body = self._create_object(obj, place.x, place.y, place.yaw)
            self.objects[obj.name] = _SimObject(spec=obj, body=body, rest_z=obj.size[2] / 2)
            # (rest_z is measured again once contacts have settled, below)
            self._by_body[body] = obj.name
        self.scene, self.seed = spec, seed
        self.order = listing_order(spec, seed, shuffle=self.settings.shuffle_order)
        self._bump()
        # Let contacts settle (objects were placed exactly on the table, so this is quiet).
        self._step(int(0.25 / self.dt))
        for placed in self.objects.values():
            placed.rest_z = self.object_pose(placed.spec.name)[0][2]
        self.sim_time = 0.0  # the clock of an episode starts when its scene is ready

        # A reset starts a new episode (or none: execute then names it).
        self.episode_id = episode_id
        if (recorder := self._recorder()) is not None:
            recorder.log_scene(self)
        return self.describe()

    def _create_object(self, spec: ObjectSpec, x: float, y: float, yaw: float) -> int:
        c = self.client
        sx, sy, sz = spec.size
        if spec.receptacle:
            return self._create_receptacle(spec, x, y, yaw)
        if spec.shape == "box":
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[sx / 2, sy / 2, sz / 2],
                                          physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[sx / 2, sy / 2, sz / 2],
                                       rgbaColor=spec.colour, physicsClientId=c)
        elif spec.shape == "sphere":
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=sx / 2, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=sx / 2, rgbaColor=spec.colour,
                                       physicsClientId=c)
        elif spec.shape == "cylinder":
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=sx / 2, height=sz,
                                          physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_CYLINDER, radius=sx / 2, length=sz,
                                       rgbaColor=spec.colour, physicsClientId=c)
        else:  # capsule: z extent includes both caps
            col = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=sx / 2, height=sz - sx,
                                          physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_CAPSULE, radius=sx / 2, length=sz - sx,
                                       rgbaColor=spec.colour, physicsClientId=c)
        orn = pb.getQuaternionFromEuler([0, 0, yaw])
        mass = 0.0 if spec.is_fixed else spec.mass   # mass 0: PyBullet keeps it in place
        body = pb.createMultiBody(mass, col, vis, [x, y, sz / 2], orn, physicsClientId=c)
        # Round things roll away on the slightest touch without some rolling resistance.
        rolling = 0.002 if spec.shape in ("sphere", "cylinder", "capsule") else 0.0
        pb.changeDynamics(body, -1, lateralFriction=spec.friction, spinningFriction=0.002,
                          rollingFriction=rolling, physicsClientId=c)
        return body

    def _create_receptacle(self, spec: ObjectSpec, x: float, y: float, yaw: float) -> int:
        """An open box fixed to the table: a floor and four walls, one body (so the
        cameras' segmentation names it as one object), its origin at the box's centre."""
        c = self.client
        slabs = receptacle_slabs(spec)
        kw = {"shapeTypes": [pb.GEOM_BOX] * len(slabs),
              "halfExtents": [list(h) for _, h in slabs],
              "physicsClientId": c}
        positions = [list(p) for p, _ in slabs]
        col = pb.createCollisionShapeArray(collisionFramePositions=positions, **kw)
        vis = pb.createVisualShapeArray(visualFramePositions=positions,
                                        rgbaColors=[list(spec.colour)] * len(slabs), **kw)
        orn = pb.getQuaternionFromEuler([0, 0, yaw])
        body = pb.createMultiBody(0.0, col, vis, [x, y, spec.size[2] / 2], orn, physicsClientId=c)
        pb.changeDynamics(body, -1, lateralFriction=spec.friction, physicsClientId=c)
        return body

    def receptacle_holding(self, name: str) -> str | None:
        """The receptacle whose inside holds ``name``'s centre (below its rim), or None."""
        pos = self.object_pose(name)[0]
        for other, placed in self.objects.items():
            spec = placed.spec
            if not spec.receptacle or other == name:
                continue
            centre, orn = self.object_pose(other)
            rot = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
            local = rot.T @ (pos - centre)   # in the receptacle's frame (origin: its centre)
            inner = np.array(spec.size) / 2 - RECEPTACLE_WALL
            if abs(local[0]) <= inner[0] and abs(local[1]) <= inner[1] \
                    and -spec.size[2] / 2 <= local[2] <= spec.size[2] / 2:
                return other
        return None

    def _settle(self, name: str) -> None:
        """Run the world until ``name`` is at rest (or ``REST_SECONDS`` passed)."""
        body = self._object(name).body
        still = 0
        for _ in range(int(REST_SECONDS / (CONTROL_EVERY * self.dt))):
            self._step(CONTROL_EVERY)
            speed = float(np.linalg.norm(pb.getBaseVelocity(body, physicsClientId=self.client)[0]))
            still = still + 1 if speed < REST_SPEED else 0
            if still >= 6:   # 0.1 s at rest
                return

    def describe(self) -> ResetReply:
        scene = self._require_scene()
        return ResetReply(
            scene=scene.name, seed=int(self.seed or 0), episode_id=self.episode_id,
            objects=[o.describe() for o in scene.objects], listed=list(self.order),
            workspace=self.workspace,
            table=self.table_info(), robot_base=self._arm.base_position,
            gripper_max_opening=GRIPPER_MAX_OPENING, task=scene.task)

    def table_info(self) -> TableInfo:
        cx, cy = TABLE_CENTRE_XY
        return TableInfo(top_z=0.0,
                         footprint_min=(cx - TABLE_SIZE[0] / 2, cy - TABLE_SIZE[1] / 2),
                         footprint_max=(cx + TABLE_SIZE[0] / 2, cy + TABLE_SIZE[1] / 2))

    @property
    def _arm(self) -> Panda:
        """The robot, there from the first reset on."""
        if self.robot is None:
            raise NoScene("the sim has no scene yet: reset it first (steerposer/sim/reset)")
        return self.robot

    def _require_scene(self) -> SceneSpec:
        if self.scene is None or self.robot is None:
            raise NoScene("the sim has no scene yet: reset it first (steerposer/sim/reset)")
        return self.scene

    def _recorder(self):
        """The current episode's recording, or None (no recordings, or no episode)."""
        if self.recordings is None or self.episode_id is None:
            return None
        return self.recordings.get(self.episode_id)

    def _start_episode(self, episode_id: str) -> None:
        if episode_id != self.episode_id:
            self.episode_id = episode_id
            if (recorder := self._recorder()) is not None:
                recorder.log_scene(self)

    # ------------------------------------------------------------------------------
    # ground truth (tests, recordings)
    # ------------------------------------------------------------------------------
    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        obj = self._object(name)
        pos, orn = pb.getBasePositionAndOrientation(obj.body, physicsClientId=self.client)
        return np.array(pos), np.array(orn)

    def object_names(self) -> list[str]:
        """The scene's objects in the order the reset listed them."""
        self._require_scene()
        return list(self.order)

    def _object(self, name: str) -> _SimObject:
        self._require_scene()
        try:
            return self.objects[name]
        except KeyError:
            raise UnknownObject(
                f"no object named {name!r} in scene {self._require_scene().name!r}; its objects are "
                f"{', '.join(sorted(self.objects))} (and {GRIPPER}, {TABLE})") from None

    # ------------------------------------------------------------------------------
    # perception
    # ------------------------------------------------------------------------------
    def _label(self, body: int, link: int) -> str | None:
        if body == self.table_body:
            return TABLE
        if self.robot is not None and body == self._arm.body:
            return GRIPPER if link >= HAND_LINK else None
        return self._by_body.get(body)

    def frames(self) -> tuple[perc.Frames, bool]:
        """The camera frames of the current state (rendered at most once per state)."""
        self._require_scene()
        frames, fresh = self.perception.frames(self.state_version, self._label)
        if fresh and (recorder := self._recorder()) is not None:
            recorder.log_frames(self, frames)
        return frames, fresh

    def observe(self, names: list[str], max_points: int = 256, include_occupancy: bool = True,
                episode_id: str | None = None) -> ObserveReply:
        """VoxPoser's ``detect`` for each name: points, position, AABB, occupancy."""
        self._require_scene()
        for name in names:  # all names checked before any work: an error is not a guess
            if name not in (GRIPPER, TABLE):
                self._object(name)
        if episode_id is not None:
            self._start_episode(episode_id)
        frames, fresh = self.frames()
        observations = []
        for name in names:
            key = (name, max_points, include_occupancy)
            if key not in frames.memo:
                frames.memo[key] = self._observation(
                    name, frames.points.get(name, np.zeros((0, 3), np.float32)),
                    max_points, include_occupancy)
            # A shallow copy keeps the memo's fields safe from a caller that reassigns
            # them; the point and voxel lists are shared (a deep copy of the table's
            # ~10k voxels would cost more than computing them).
            observations.append(frames.memo[key].model_copy())
        reply = ObserveReply(objects=observations, gripper=self.gripper_state(),
                             table=self.table_info(), workspace=self.workspace,
                             sim_time=self.sim_time,
                             perception_seconds=frames.render_seconds if fresh else 0.0)
        if (recorder := self._recorder()) is not None:
            recorder.log_observation(self, reply)
        return reply

    def _observation(self, name: str, points: np.ndarray, max_points: int,
                     include_occupancy: bool) -> ObjectObservation:
        yaw = None
        if name == GRIPPER:
            # The gripper is known from kinematics, seen or not (at home it is out of the
            # cameras' view): its grasp point, and the box of the hand and fingers.
            # Its points and occupancy are what the cameras saw of it, maybe none.
            position = self._arm.ee_pose()[0]
            boxes = [pb.getAABB(self._arm.body, link, physicsClientId=self.client)
                     for link in (HAND_LINK, *FINGER_LINKS)]
            lo = np.min([b[0] for b in boxes], axis=0)
            hi = np.max([b[1] for b in boxes], axis=0)
        elif len(points) == 0:
            raise NotVisible(f"{name!r} is not seen by any camera "
                             f"({', '.join(c.name for c in self.perception.cameras)})")
        else:
            position, lo, hi = points.mean(axis=0), points.min(axis=0), points.max(axis=0)
            if name != TABLE:
                yaw = perc.grasp_yaw(points)
        wire = np.round(perc.subsample(points, max_points).astype(np.float64), 4)
        voxels = (perc.occupancy(points, self.workspace) if include_occupancy and len(points)
                  else np.zeros((0, 3), dtype=int))
        return ObjectObservation(
            name=name, position=_vec(position), aabb_min=_vec(lo), aabb_max=_vec(hi),
            points=[tuple(p) for p in wire.tolist()], n_points=int(len(points)),
            occupancy=[tuple(v) for v in voxels.astype(int).tolist()], grasp_yaw=yaw,
            receptacle=name in self.objects and self.objects[name].spec.receptacle)

    def gripper_state(self) -> GripperState:
        pos, orn = self._arm.ee_pose()
        return GripperState(position=tuple(float(v) for v in pos),
                            orientation=tuple(float(v) for v in orn),
                            opening=self._arm.finger_opening(),
                            is_open=self._arm.gripper_open, holding=self.held_object())

    def held_object(self) -> str | None:
        """The object touched by both fingers, if any."""
        touching = []
        for link in FINGER_LINKS:
            contacts = pb.getContactPoints(bodyA=self._arm.body, linkIndexA=link,
                                           physicsClientId=self.client)
            touching.append({self._by_body[c[2]] for c in contacts if c[2] in self._by_body})
        both = touching[0] & touching[1]
        return sorted(both)[0] if both else None

    # ------------------------------------------------------------------------------
    # execution
    # ------------------------------------------------------------------------------
    def execute(self, waypoints: list[Waypoint], episode_id: str | None = None) -> ExecuteReply:
        """Follow the waypoints; report what was grasped and whether all were reached.

        Every waypoint is checked (finite numbers, above the table, reachable by IK)
        before the robot moves: a trajectory with a bad waypoint is refused whole and
        the world is left exactly as it was.
        """
        self._require_scene()
        if not waypoints:
            raise InvalidWaypoint("a trajectory needs at least one waypoint")
        if episode_id is not None:
            self._start_episode(episode_id)
        # In process an execution may belong to no episode: it is then not recorded.
        episode = self.episode_id or "ep-none"
        wall_start = time.perf_counter()
        targets = [self._checked_target(i, wp) for i, wp in enumerate(waypoints)]

        # Reachability, on the kinematic shadow, chained from the current joints.
        seed = self._arm.joint_positions()
        for i, (pos, orn, _, _) in enumerate(targets):
            if pos[2] < self.table_info().top_z - BELOW_TABLE_MARGIN:
                return self._refused(episode, wall_start, "unreachable",
                                     f"waypoint {i} at {_fmt(pos)} is below the table top")
            sol = self._arm.solve_ik(pos, orn, seed_joints=seed)
            if (sol.position_error > REACH_POSITION_TOLERANCE
                    or sol.orientation_error > REACH_ORIENTATION_TOLERANCE):
                dist = float(np.linalg.norm(np.asarray(pos) - np.asarray(self._arm.base_position)))
                return self._refused(
                    episode, wall_start, "unreachable",
                    f"waypoint {i} at {_fmt(pos)} is out of reach ({dist:.2f} m from the "
                    f"base; IK misses it by {sol.position_error * 100:.1f} cm and "
                    f"{math.degrees(sol.orientation_error):.0f} deg)")
            seed = sol.joints

        run = _Execution(start_time=self.sim_time, recorder=self._recorder(),
                         grasped=self.held_object())
        commanded = self._arm.ee_pose()
        joints = self._arm.joint_positions()
        reached = 0
        failure: str | None = None
        reason: str | None = None
        for i, target in enumerate(targets):
            # Stop precisely where the gripper acts and at the end; pass through the rest.
            precise = i == len(targets) - 1 or target.gripper_open != self._arm.gripper_open
            failure, reason, joints = self._move(
                run, i, commanded, target, joints,
                ARRIVAL_TOLERANCE if precise else PASS_TOLERANCE)
            if failure is not None:
                break
            commanded = (target.position, target.orientation)
            if target.gripper_open != self._arm.gripper_open:
                letting_go = self.held_object() if target.gripper_open else None
                self._arm.command_gripper(target.gripper_open)
                failure, reason = self._actuate_gripper(run, i)
                if letting_go is not None and self.held_object() is None:
                    run.released = letting_go
                if failure is not None:
                    break
            reached += 1
        if failure is not None:
            # Hold still where the robot is, so the world stays usable.
            self._arm.command_arm(self._arm.joint_positions())
            self._step(CONTROL_EVERY * 5)

        placed_in = None
        if run.released is not None:
            # where a dropped object ends up is known once it has stopped falling
            self._settle(run.released)
            placed_in = self.receptacle_holding(run.released)
        holding = self.held_object()
        reply = ExecuteReply(
            episode_id=episode, completed=failure is None, grasped_object=run.grasped,
            lifted=run.lifted, holding=holding, failure=failure, reason=reason,
            waypoints_reached=reached, sim_seconds=round(self.sim_time - run.start_time, 4),
            wall_seconds=round(time.perf_counter() - wall_start, 4),
            ee_path=_thin(run.path, PATH_POINTS_ON_WIRE), released_object=run.released,
            placed_in=placed_in)
        if run.recorder is not None:
            run.recorder.log_execution(self, run.path, reply)
        return reply

    def _checked_target(self, index: int, wp: Waypoint) -> _Target:
        values = list(wp.position) + list(wp.orientation) + ([wp.speed] if wp.speed else [])
        if not all(math.isfinite(v) for v in values):
            raise InvalidWaypoint(f"waypoint {index} has a non-finite number: "
                                  f"position {wp.position}, orientation {wp.orientation}, "
                                  f"speed {wp.speed}")
        orn = np.asarray(wp.orientation, dtype=float)
        norm = float(np.linalg.norm(orn))
        if norm < 1e-6:
            raise InvalidWaypoint(f"waypoint {index} has a zero quaternion; "
                                  "(1, 0, 0, 0) is the gripper pointing down")
        speed = min(MAX_SPEED, wp.speed or self.settings.default_speed)
        return _Target(np.asarray(wp.position, dtype=float), orn / norm, wp.gripper_open, speed)

    def _refused(self, episode: str, wall_start: float, failure: str, reason: str) -> ExecuteReply:
        reply = ExecuteReply(episode_id=episode, completed=False, failure=failure, reason=reason,
                             grasped_object=None, holding=self.held_object(),
                             wall_seconds=round(time.perf_counter() - wall_start, 4))
        recorder = self._recorder()
        if recorder is not None:
            recorder.log_execution(self, [], reply)
        return reply

    def _move(self, run: _Execution, index: int, start: tuple[np.ndarray, np.ndarray],
              target: _Target, joints, tolerance: float):
        """Interpolate the grasp point from ``start`` (position, orientation) to the
        waypoint ``index``, then wait for it to arrive within ``tolerance`` (m)."""
        from_pos, from_orn = start
        to_pos, to_orn, speed = target.position, target.orientation, target.speed
        distance = float(np.linalg.norm(to_pos - from_pos))
        turn = quat_angle(from_orn, to_orn)
        tick = CONTROL_EVERY * self.dt
        duration = max(distance / speed, turn / ANGULAR_SPEED, tick)
        t = 0.0
        while True:
            if self.sim_time - run.start_time > self.settings.max_trajectory_seconds:
                return ("timeout", f"the trajectory took over "
                        f"{self.settings.max_trajectory_seconds:.0f} s of simulated time "
                        f"(waypoint {index})", joints)
            t += tick
            a = min(1.0, t / duration)
            target_pos = from_pos + a * (to_pos - from_pos)
            target_orn = _slerp(from_orn, to_orn, a)
            joints = self._arm.solve_ik(target_pos, target_orn, seed_joints=joints,
                                         iterations=TRACKING_IK_ITERATIONS).joints
            self._arm.command_arm(joints)
            self._step(CONTROL_EVERY)
            collision = self._collision()
            if collision:
                return "collision", f"moving to waypoint {index}: {collision}", joints
            self._track(run)
            if a >= 1.0:
                error = float(np.linalg.norm(self._arm.ee_pose()[0] - to_pos))
                if error < tolerance:
                    return None, None, joints
                if t > duration + SETTLE_SECONDS:
                    return ("timeout", f"waypoint {index} at {_fmt(to_pos)} not reached: the "
                            f"gripper stopped {error * 100:.1f} cm short "
                            f"(blocked, or pressing on something)", joints)

    def _actuate_gripper(self, run: _Execution, index: int):
        steps = int(GRIPPER_SECONDS / (CONTROL_EVERY * self.dt))
        previous = self._arm.finger_opening()
        for k in range(steps):
            self._step(CONTROL_EVERY)
            collision = self._collision()
            if collision:
                return "collision", f"{'opening' if self._arm.gripper_open else 'closing'} the " \
                                    f"gripper at waypoint {index}: {collision}"
            self._track(run)
            opening = self._arm.finger_opening()
            if k > 5 and abs(opening - previous) < 1e-5:
                break  # fingers stopped: open, shut, or squeezing an object
            previous = opening
        return None, None

    def _collision(self) -> str | None:
        """A contact the robot must not make, described; None when all is well."""
        robot = self._arm.body
        for c in pb.getContactPoints(bodyA=robot, physicsClientId=self.client):
            other, link, force = c[2], c[3], c[9]
            if other == robot:
                continue
            what = "the table" if other == self.table_body else self._by_body.get(other, "something")
            if link in FINGER_LINKS:
                if other == self.table_body and force > FINGER_TABLE_FORCE_LIMIT:
                    return f"a finger pressed on the table with {force:.0f} N"
                continue
            if link == HAND_LINK and other != self.table_body and force <= HAND_FORCE_LIMIT:
                continue  # the palm brushing an object is no collision
            link_name = pb.getJointInfo(robot, link, physicsClientId=self.client)[12].decode() \
                if link >= 0 else "panda_link0"
            return f"{link_name} hit {what} ({force:.0f} N)"
        return None

    def _track(self, run: _Execution) -> None:
        pos, orn = self._arm.ee_pose()
        run.path.append((float(pos[0]), float(pos[1]), float(pos[2])))
        if not self._arm.gripper_open:
            held = self.held_object()
            if held is not None:
                run.grasped = held
                if self.object_pose(held)[0][2] > self.objects[held].rest_z + LIFT_HEIGHT:
                    run.lifted = True
        if run.recorder is not None:
            run.recorder.log_step(self, pos, orn)

    def _step(self, n: int) -> None:
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
        self.sim_time += n * self.dt
        self._bump()

    def _bump(self) -> None:
        self.state_version += 1

    # ------------------------------------------------------------------------------
    def close_episode(self, episode_id: str) -> str | None:
        """Finish the episode's recording (the world itself stays as it is); its path, or
        None when nothing was recorded for it."""
        path = self.recordings.close_episode(episode_id) if self.recordings is not None else None
        return str(path) if path is not None else None

    def close(self) -> None:
        self.robot = None
        self.shadow.close()
        if pb.isConnected(self.client):
            pb.disconnect(self.client)
        if self.recordings is not None:
            self.recordings.close()

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _vec(values) -> tuple[float, float, float]:
    return tuple(float(v) for v in values)  # type: ignore[return-value]


def _fmt(pos) -> str:
    return "(" + ", ".join(f"{float(v):.3f}" for v in pos) + ")"


def _slerp(q1: np.ndarray, q2: np.ndarray, a: float) -> np.ndarray:
    dot = float(np.dot(q1, q2))
    if dot < 0.0:
        q2, dot = -q2, -dot
    if dot > 0.9995:
        q = q1 + a * (q2 - q1)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - a) * theta) * q1 + math.sin(a * theta) * q2) / math.sin(theta)


def _thin(path: list, n: int) -> list:
    if len(path) <= n:
        return [tuple(round(v, 4) for v in p) for p in path]
    idx = np.linspace(0, len(path) - 1, n).round().astype(int)
    return [tuple(round(v, 4) for v in path[i]) for i in idx]
