"""Rerun recordings of the sim, one per episode.

Each episode gets ``rr.RecordingStream("steerposer", recording_id=<episode_id>)`` saved
to ``<data_dir>/recordings/<episode_id>.sim.rrd``. The planner writes its own file with
the same recording id, and the viewer merges the two. Entity paths:

- ``world/table``, ``world/objects/<name>``: the scene as boxes/ellipsoids/cylinders,
  posed over time while the robot moves;
- ``world/robot/links``: the Panda's link origins; ``world/robot/ee``: the grasp-point
  frame; ``world/robot/ee_path``: the executed end-effector path of each execution;
- ``world/cameras/<camera>``: pinhole, colour, depth and segmentation images;
- ``world/perception/<name>``: the points and bounding box each detection returned;
- ``outcome``: one text line per execution.

The recording is named "<episode> on <robot>" and carries a ``robot`` property (``id``):
the robot (``STEERPOSER_ROBOT_ID``) whose sim recorded it.

Timeline ``sim_time`` is the simulation clock (seconds since the reset).
With ``serve_url`` every recording is also streamed to a Rerun gRPC proxy (``--serve``).
"""
from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

import numpy as np  # noqa: E402
import pybullet as pb  # noqa: E402
import rerun as rr  # noqa: E402

from schemas.events import DEFAULT_ROBOT  # noqa: E402
from services.sim.scene import receptacle_slabs  # noqa: E402
from spine.recordings import APPLICATION_ID, tag_robot  # noqa: E402

SERVICE = "sim"
#: While the robot moves (60 controller ticks per simulated second): object poses every
#: 3rd tick, the arm's link chain every 15th; the end-effector frame every tick.
POSE_EVERY = 3
LINKS_EVERY = 15


def recording_path(data_dir: Path, episode_id: str, service: str = SERVICE) -> Path:
    return Path(data_dir) / "recordings" / f"{episode_id}.{service}.rrd"


class EpisodeRecording:
    """One episode's stream; the world calls the ``log_*`` hooks."""

    def __init__(self, episode_id: str, path: Path, serve_url: str | None = None,
                 robot_id: str = DEFAULT_ROBOT):
        self.episode_id = episode_id
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=episode_id)
        sinks: list[Any] = [rr.FileSink(str(path))]
        if serve_url:
            sinks.append(rr.GrpcSink(serve_url))
        self.stream.set_sinks(*sinks)
        self.stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        tag_robot(self.stream, episode_id, robot_id)
        self._ticks = 0
        self._times: list[float] = []
        self._ee: list = []
        self._opening: list[float] = []
        self._pose_times: list[float] = []
        self._poses: dict[str, list] = {}

    def _at(self, world) -> None:
        self.stream.set_time("sim_time", duration=float(world.sim_time))

    # --- hooks ------------------------------------------------------------------------
    def log_scene(self, world) -> None:
        self._at(world)
        s = self.stream
        info = world.table_info()
        lo, hi = np.array(info.footprint_min), np.array(info.footprint_max)
        s.log("world/table", rr.Boxes3D(centers=[[*(lo + hi) / 2, info.top_z - 0.025]],
                                        half_sizes=[[*(hi - lo) / 2, 0.025]],
                                        colors=[[158, 128, 97]], fill_mode="solid"), static=True)
        ws = world.workspace
        s.log("world/workspace", rr.Boxes3D(
            mins=[ws.bounds_min], sizes=[np.subtract(ws.bounds_max, ws.bounds_min)],
            colors=[[120, 120, 120]], labels=[f"workspace {ws.voxels[0]}^3 voxels"]), static=True)
        for obj in world.scene.objects:
            s.log(f"world/objects/{obj.name}", _shape(obj), static=True)
        lines = [f"scene {world.scene.name!r}, seed {world.seed}"]
        lines += [f"- {o.name}: {'receptacle, ' if o.receptacle else ''}"
                  f"{'fixed, ' if o.is_fixed else ''}{o.shape} {o.size}, {o.mass} kg, "
                  f"{o.attributes}"
                  for o in map(world.scene.object, world.object_names())]  # as listed
        if world.scene.task is not None:
            lines.append(f"task: {world.scene.task.model_dump(exclude_none=True)}")
        s.log("scene", rr.TextDocument("\n".join(lines)), static=True)
        self._log_poses(world)
        self._log_robot(world)
        self.flush()

    def log_frames(self, world, frames) -> None:
        self._at(world)
        for view in frames.cameras:
            cam = view.camera
            path = f"world/cameras/{cam.name}"
            cam_to_world = np.linalg.inv(view.view)
            self.stream.log(path, rr.Transform3D(translation=cam_to_world[:3, 3],
                                                 mat3x3=cam_to_world[:3, :3]))
            h, w = view.depth_m.shape
            focal = 0.5 * h / np.tan(np.radians(cam.fov_deg) / 2)
            self.stream.log(path, rr.Pinhole(focal_length=float(focal), width=w, height=h,
                                             camera_xyz=rr.ViewCoordinates.RUB))
            self.stream.log(f"{path}/rgb", rr.Image(view.rgb))
            depth = np.where(np.isfinite(view.depth_m), view.depth_m, 0.0).astype(np.float32)
            self.stream.log(f"{path}/depth", rr.DepthImage(depth, meter=1.0))
            body = np.where(view.segmentation >= 0, view.segmentation & 0xFFFFFF, 0)
            self.stream.log(f"{path}/segmentation", rr.SegmentationImage(body.astype(np.uint16)))

    def log_observation(self, world, reply) -> None:
        self._at(world)
        for obs in reply.objects:
            colour = _colour_of(world, obs.name)
            self.stream.log(f"world/perception/{obs.name}",
                            rr.Points3D(obs.points, colors=[colour], radii=0.003))
            self.stream.log(f"world/perception/{obs.name}/aabb",
                            rr.Boxes3D(mins=[obs.aabb_min],
                                       sizes=[np.subtract(obs.aabb_max, obs.aabb_min)],
                                       colors=[colour], labels=[obs.name]))
        self.flush()

    def log_step(self, world, ee_pos, ee_orn) -> None:
        """Buffer one controller tick; :meth:`log_execution` sends the ticks as columns.

        One ``log`` call costs ~0.5 ms in the SDK, more than a tick of physics: logging
        every tick halved the real-time factor. Columns cost one call per entity.
        """
        self._ticks += 1
        self._times.append(float(world.sim_time))
        self._ee.append((tuple(ee_pos), tuple(ee_orn)))
        self._opening.append(world.robot.finger_opening())
        if self._ticks % POSE_EVERY == 0:
            self._pose_times.append(float(world.sim_time))
            for name in world.objects:
                self._poses.setdefault(name, []).append(world.object_pose(name))
        if self._ticks % LINKS_EVERY == 0:
            self._at(world)
            self._log_robot(world)

    def log_execution(self, world, path, reply) -> None:
        self._send_ticks()
        self._at(world)
        if len(path) >= 2:
            self.stream.log("world/robot/ee_path", rr.LineStrips3D([path], colors=[[255, 200, 0]],
                                                                   radii=0.002))
        self._log_poses(world)
        self._log_robot(world)
        verdict = "completed" if reply.completed else f"not completed ({reply.failure})"
        released = (f" released={reply.released_object} placed_in={reply.placed_in}"
                    if reply.released_object else "")
        self.stream.log("outcome", rr.TextLog(
            f"{verdict}; grasped={reply.grasped_object} lifted={reply.lifted} "
            f"holding={reply.holding}{released}; {reply.reason or ''}",
            level="INFO" if reply.completed else "WARN"))
        if reply.released_object:
            # where the let-go object came to rest, and in which receptacle (or none)
            pos = world.object_pose(reply.released_object)[0]
            where = reply.placed_in or "no receptacle"
            self.stream.log("world/outcome/placed", rr.Points3D(
                [pos], radii=0.012, labels=[f"{reply.released_object} -> {where}"],
                colors=[[40, 200, 80] if reply.placed_in else [230, 60, 60]]))
        self.flush()

    def _send_ticks(self) -> None:
        if self._times:
            times = rr.TimeColumn("sim_time", duration=self._times)
            self.stream.send_columns("world/robot/ee", indexes=[times], columns=rr.Transform3D.columns(
                translation=[p for p, _ in self._ee], quaternion=[q for _, q in self._ee]))
            self.stream.send_columns("gripper/opening", indexes=[times],
                                     columns=rr.Scalars.columns(scalars=self._opening))
        if self._pose_times:
            times = rr.TimeColumn("sim_time", duration=self._pose_times)
            for name, poses in self._poses.items():
                self.stream.send_columns(
                    f"world/objects/{name}", indexes=[times],
                    columns=rr.Transform3D.columns(translation=[p for p, _ in poses],
                                                   quaternion=[q for _, q in poses]))
        self._times, self._ee, self._opening = [], [], []
        self._pose_times, self._poses = [], {}

    # --- helpers ------------------------------------------------------------------------
    def _log_poses(self, world) -> None:
        for name in world.objects:
            pos, orn = world.object_pose(name)
            self.stream.log(f"world/objects/{name}",
                            rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=orn)))

    def _log_robot(self, world) -> None:
        robot = world.robot
        states = pb.getLinkStates(robot.body, list(range(pb.getNumJoints(robot.body,
                                  physicsClientId=world.client))), physicsClientId=world.client)
        origins = [s[4] for s in states]
        self.stream.log("world/robot/links", rr.LineStrips3D([origins[:9]], colors=[[230, 230, 230]],
                                                             radii=0.01))
        pos, orn = robot.ee_pose()
        self.stream.log("world/robot/ee", rr.Transform3D(
            translation=pos, quaternion=rr.Quaternion(xyzw=orn)), rr.TransformAxes3D(0.08))

    def flush(self) -> None:
        self.stream.flush(timeout_sec=10.0)

    def close(self) -> None:
        self._send_ticks()
        self.flush()
        self.stream.disconnect()


class Recordings:
    """Opens a recording the first time an episode is named; one open at a time.

    A recording is finished (footer written, ``rerun rrd verify`` passes) when its episode
    is closed (:meth:`close_episode`, the planner's call), when another episode starts,
    or when the sim stops. A closed episode is not recorded again: a late call for it
    must not overwrite its finished file.
    """

    def __init__(self, data_dir: Path, serve_url: str | None = None,
                 robot_id: str = DEFAULT_ROBOT):
        self.data_dir = Path(data_dir)
        self.serve_url = serve_url
        self.robot_id = robot_id
        self.current: EpisodeRecording | None = None
        self._closed: OrderedDict[str, None] = OrderedDict()

    def get(self, episode_id: str) -> EpisodeRecording | None:
        if episode_id in self._closed:
            return None
        if self.current is None or self.current.episode_id != episode_id:
            if self.current is not None:
                self.current.close()
            self.current = EpisodeRecording(episode_id, recording_path(self.data_dir, episode_id),
                                            self.serve_url, self.robot_id)
        return self.current

    def close_episode(self, episode_id: str) -> Path | None:
        """Finish ``episode_id``'s recording; its path, or None if it was never recorded."""
        path = recording_path(self.data_dir, episode_id)
        if self.current is not None and self.current.episode_id == episode_id:
            self.close()
        elif episode_id not in self._closed and not path.exists():
            return None
        self._closed[episode_id] = None
        while len(self._closed) > 10_000:
            self._closed.popitem(last=False)
        return path

    def close(self) -> None:
        if self.current is not None:
            self.current.close()
            self.current = None


def _rgb255(colour) -> list[int]:
    return [int(round(255 * c)) for c in colour[:3]]


def _colour_of(world, name: str) -> list[int]:
    if name in world.objects:
        return _rgb255(world.objects[name].spec.colour)
    return [200, 200, 200] if name == "gripper" else [158, 128, 97]


def _shape(obj):
    """The object's shape in its own frame (poses are logged as transforms)."""
    sx, sy, sz = obj.size
    colour = [_rgb255(obj.colour)]
    if obj.receptacle:   # an open box: its floor and walls, as the physics has them
        slabs = receptacle_slabs(obj)
        return rr.Boxes3D(centers=[c for c, _ in slabs], half_sizes=[h for _, h in slabs],
                          colors=colour * len(slabs), fill_mode="solid",
                          labels=[obj.name] + [""] * (len(slabs) - 1))
    if obj.shape == "box":
        return rr.Boxes3D(half_sizes=[[sx / 2, sy / 2, sz / 2]], colors=colour, labels=[obj.name],
                          fill_mode="solid")
    if obj.shape == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[sx / 2] * 3], colors=colour, labels=[obj.name],
                               fill_mode="solid")
    if obj.shape == "cylinder":
        return rr.Cylinders3D(lengths=[sz], radii=[sx / 2], colors=colour, labels=[obj.name],
                              fill_mode="solid")
    return rr.Capsules3D(lengths=[sz - sx], radii=[sx / 2], colors=colour, labels=[obj.name],
                         translations=[[0, 0, -(sz - sx) / 2]])
