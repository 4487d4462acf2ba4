"""The planner's Rerun recording of an episode: code, value maps, path, alpha.

Saved as ``<data_dir>/recordings/<episode_id>.planner.rrd`` with
``recording_id=<episode_id>``, the same id as the sim's file, so the viewer shows both
as one recording (``rerun <data_dir>/recordings/<episode_id>.*.rrd``). Entity paths
(world coordinates in metres, like the sim's ``world/...``):

- ``planner/code/<n>_<lmp>``: each LMP call's generated code (Markdown text);
- ``planner/alpha/<concept>``: the alpha the episode used (scalars);
- ``world/planner/<n>/maps/<kind>``: the non-neutral voxels of each value map
  (affordance, avoidance, gripper closed, slow velocity) as points, coloured by value;
- ``world/planner/<n>/cost``: a thinned sample of the cost map;
- ``world/planner/<n>/path``: the smoothed path; ``.../waypoints``: the waypoints sent;
- ``planner/outcome``: the task, the decision's options and choice, what was grasped and
  where it came to rest; ``world/planner/receptacles/<name>``: each receptacle as the
  cameras last saw it; ``world/planner/outcome/placed``: where the put object lies.

Named "<episode> on <robot>", with a ``robot`` property (``id``), like the sim's file.
Timeline ``planner_step``: one step per execute call.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

import numpy as np  # noqa: E402
import rerun as rr  # noqa: E402

from schemas.events import DEFAULT_ROBOT  # noqa: E402
from services.planner.value_maps import Workspace  # noqa: E402
from spine.recordings import APPLICATION_ID, tag_robot  # noqa: E402

SERVICE = "planner"
_MAX_POINTS = 20_000
_COLOURS = {"affordance": (40, 200, 80), "avoidance": (230, 60, 60),
            "gripper": (60, 120, 230), "velocity": (230, 180, 40)}


def _marked(kind: str, values: np.ndarray) -> np.ndarray:
    """The voxels where a map says something (its non-neutral values)."""
    if kind == "gripper":
        return values < 0.5                   # closed
    if kind == "velocity":
        return np.abs(values - 1.0) > 1e-3    # not the normal speed
    return values > 0


def recording_path(data_dir: Path, episode_id: str) -> Path:
    return Path(data_dir) / "recordings" / f"{episode_id}.{SERVICE}.rrd"


class EpisodeRecording:
    def __init__(self, episode_id: str, path: Path, serve_url: str | None = None,
                 robot_id: str = DEFAULT_ROBOT):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=episode_id)
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if serve_url:
            sinks.append(rr.GrpcSink(serve_url))
        self.stream.set_sinks(*sinks)
        tag_robot(self.stream, episode_id, robot_id)
        self._calls = 0

    def log_alpha(self, alpha: dict[str, float]) -> None:
        self.stream.set_time("planner_step", sequence=0)
        for concept, value in sorted(alpha.items()):
            self.stream.log(f"planner/alpha/{concept}", rr.Scalars(float(value)))
        text = ", ".join(f"{c}={v:+.2f}" for c, v in sorted(alpha.items())) or "none (alpha 0)"
        self.stream.log("planner/alpha_used", rr.TextDocument(f"alpha: {text}"), static=True)

    def log_code(self, call) -> None:
        self._calls += 1
        steering = ", ".join(f"{c}={v:+.2f}" for c, v in call.steering.items()) or "unsteered"
        notes = "".join(f"\n- {r}" for r in call.repairs)
        if call.probabilities:  # the decision LMP: its answer and how sure it was
            notes += "\n- probabilities: " + ", ".join(
                f"{o} {p:.2f}" for o, p in sorted(call.probabilities.items(), key=lambda x: -x[1]))
        body = (f"**{call.lmp}**(`{call.query}`) — {steering}, {call.new_tokens} new tokens, "
                f"{call.seconds:.2f} s{' (cached)' if call.from_cache else ''}\n\n"
                f"```python\n{call.code}\n```\n{('notes:' + notes) if notes else ''}")
        self.stream.log(f"planner/code/{self._calls:02d}_{call.lmp}",
                        rr.TextDocument(body, media_type=rr.MediaType.MARKDOWN), static=True)

    def log_plan(self, index: int, maps: dict[str, np.ndarray], result, workspace: Workspace,
                 waypoints) -> None:
        s = self.stream
        s.set_time("planner_step", sequence=index + 1)
        base = f"world/planner/{index}"
        for kind, values in maps.items():
            if kind == "rotation":
                continue
            idx = np.argwhere(_marked(kind, values))
            if len(idx) > _MAX_POINTS:
                idx = idx[np.linspace(0, len(idx) - 1, _MAX_POINTS).astype(int)]
            if len(idx):
                s.log(f"{base}/maps/{kind}", rr.Points3D(workspace.to_world(idx),
                                                        colors=[_COLOURS.get(kind, (200, 200, 200))],
                                                        radii=0.003))
        cost = result.cost_map[::4, ::4, ::4]
        idx = np.argwhere(cost < 0.35) * 4
        values = result.cost_map[idx[:, 0], idx[:, 1], idx[:, 2]] if len(idx) else np.zeros(0)
        if len(idx):
            shade = (255 * (1 - values / 0.35)).astype(np.uint8)
            colours = np.stack([shade, shade // 2, 255 - shade], axis=1)
            s.log(f"{base}/cost", rr.Points3D(workspace.to_world(idx), colors=colours, radii=0.002))
        s.log(f"{base}/path", rr.LineStrips3D([workspace.to_world(result.path_voxels)],
                                              colors=[(255, 255, 255)], radii=0.002))
        s.log(f"{base}/waypoints", rr.Points3D(
            [w.position for w in waypoints], radii=0.006,
            colors=[(60, 200, 60) if w.gripper_open else (220, 40, 40) for w in waypoints]))

    def log_outcome(self, closed, observation=None) -> None:
        """The episode's result (an EpisodeClosed) and, for a put-into, the receptacles
        and where the object came to rest, from the planner's last observation."""
        s = self.stream
        s.set_time("planner_step", sequence=max(1, self._calls))
        lines = [f"task: {closed.task_kind or 'grasp'}",
                 f"options: {', '.join(closed.objects) or '-'}",
                 f"chosen: {closed.chosen_object or '-'}",
                 f"grasped: {closed.grasped_object or '-'}"]
        if closed.task_kind == "put_into":
            lines.append(f"placed in: {closed.placed_in or 'no receptacle'}")
        lines.append("success" if closed.success else
                     f"failure: {closed.failure_mode}: {closed.reason or ''}")
        s.log("planner/outcome", rr.TextDocument("\n".join(lines)), static=True)
        if observation is None or closed.task_kind != "put_into":
            return
        for obs in observation.objects:
            if obs.receptacle:
                chosen = obs.name == closed.chosen_object
                s.log(f"world/planner/receptacles/{obs.name}", rr.Boxes3D(
                    mins=[obs.aabb_min], sizes=[np.subtract(obs.aabb_max, obs.aabb_min)],
                    labels=[obs.name + (" (chosen)" if chosen else "")],
                    colors=[(40, 200, 80) if chosen else (160, 160, 160)]))
            elif obs.name == closed.grasped_object and obs.n_points:
                s.log("world/planner/outcome/placed", rr.Points3D(
                    [obs.position], radii=0.012,
                    labels=[f"{obs.name} -> {closed.placed_in or 'no receptacle'}"],
                    colors=[(40, 200, 80) if closed.success else (230, 60, 60)]))

    def close(self) -> str:
        self.stream.flush(timeout_sec=10.0)
        self.stream.disconnect()
        return str(self.path)


def recorder_factory(data_dir: Path, serve_url: str | None = None,
                     robot_id: str = DEFAULT_ROBOT):
    def make(episode_id: str) -> EpisodeRecording:
        return EpisodeRecording(episode_id, recording_path(data_dir, episode_id), serve_url,
                                robot_id)
    return make
