"""One episode: TaskRequested -> decision -> LMP code in the sandbox -> plans -> sim -> close.

:class:`EpisodeRunner` is the planner's core and needs no bus: it takes a language model
(:mod:`llm_client`), a world (the sim over the bus, or ``services.sim.world.SimWorld`` in
process — both have ``reset/observe/execute`` with the models of :mod:`schemas.sim`), and a
``publish`` callable for events. The service wires these to the bus.

What the generated code may know about the scene is computed here, before the code
runs: per object its voxel position (the sim's grasp point: the middle of its box, raised
so the hand clears its top), its voxel bounding box, and the gripper's voxel. That data is
what the sandbox child receives; it never sees the sim.
"""
from __future__ import annotations

import logging
import math
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from schemas.events import (
    EpisodeClosed,
    EventBase,
    LmpCodeGenerated,
    TaskRequested,
    TrajectoryPlanned,
    Waypoint,
)
from schemas.grasping import grasp_point, top_down_orientation  # pure functions
from schemas.llm import Steering
from schemas.sim import ExecuteReply, ObjectObservation, ObserveReply, ResetReply
from services.planner.lmps import DECISION_LMP, LmpCall, LmpRuntime
from services.planner.path_planning import PlannerWeights, PlanningError, plan, to_world_waypoints
from services.planner.sandbox import Sandbox, SandboxLimits, SandboxResult
from services.planner.tasks import (
    PUT_INTO,
    DecisionContexts,
    TaskPlan,
    judge_put_into,
    resolve_task,
)
from services.planner.value_maps import GRID, Workspace

SOURCE = "planner"
log = logging.getLogger("steerposer.planner")
#: EpisodeClosed.failure_mode of an episode the planner's stop cut short (or never ran).
INTERRUPTED = "interrupted"
STOPPING_REASON = "the planner is stopping"
#: EpisodeClosed.failure_mode of an episode whose robot (its sim) went away during it.
ROBOT_LOST = "robot_lost"


class EpisodeInterrupted(Exception):
    """Raised at the episode's next step once :attr:`EpisodeRunner.stopping` is set."""


class World(Protocol):
    def reset(self, seed: int = 0, scene: str | None = None,
              episode_id: str | None = None) -> ResetReply: ...

    def observe(self, names: list[str], max_points: int = 256, include_occupancy: bool = True,
                episode_id: str | None = None) -> ObserveReply: ...

    def execute(self, waypoints: list[Waypoint], episode_id: str | None = None) -> ExecuteReply: ...

    # Optional: ``close_episode(episode_id) -> str | None`` finishes the world's recording
    # of the episode and returns its path (the sim's; BusWorld, SimWorld).


class Recorder(Protocol):
    """What an episode shows in Rerun (services.planner.recording.EpisodeRecording)."""

    def log_code(self, call: LmpCall) -> None: ...

    def log_plan(self, index: int, maps: dict[str, np.ndarray], result, workspace: Workspace,
                 waypoints: list[Waypoint]) -> None: ...

    def log_alpha(self, alpha: dict[str, float]) -> None: ...

    def close(self) -> str | None: ...

    # Optional: ``log_outcome(closed, observation)`` shows the result (the task, where the
    # object came to rest) before the recording is closed.


@dataclass(frozen=True)
class EpisodeOptions:
    #: "decision": a steered decision LMP picks the object, code LMPs unsteered (default);
    #: "planner": no decision LMP, the planner LMP itself is steered (the paper's setup).
    steering_mode: str = "decision"
    #: Further LMPs to steer in any mode (e.g. {"composer"}); the paper steered the planner.
    extra_steered: frozenset[str] = frozenset()
    #: Steering layers sent with every steered call; None: llm_steer's configured layers.
    layers: tuple[int, ...] | None = None
    sandbox: SandboxLimits = SandboxLimits()
    weights: PlannerWeights = PlannerWeights()
    #: Grasps end with a vertical descent from this height (metres) above the target.
    approach_height: float = 0.10
    #: Speed (m/s) of the vertical descent (the sim's scripted grasp uses 0.15).
    descend_speed: float = 0.15
    #: A grasp whose rotation map turns the hand sideways needs an object at least this
    #: tall (metres): below it the sideways hand's lower finger is in the table, and the
    #: grasp is made pointing down instead (seen: a letter opener 2.2 cm tall, the
    #: composer's rotation copied from the "bottle from the side" example).
    side_grasp_min_height: float = 0.06
    #: A held object let go into a receptacle hangs this far (metres) above its rim at
    #: least, on the way and where it is let go.
    release_clearance: float = 0.04
    default_scene: str | None = None


@dataclass
class _EpisodeRecord:
    """What one episode accumulates while it runs, for its events and its report: the
    runner and the sandbox's host (nested LMP code, execute) both add to it."""

    #: where the Rerun recording goes, or None
    recorder: Recorder | None = None
    calls: list[LmpCall] = field(default_factory=list)
    executions: list[ExecuteReply] = field(default_factory=list)
    plans: list[TrajectoryPlanned] = field(default_factory=list)
    timings: dict[str, float] = field(
        default_factory=lambda: {"llm": 0.0, "planning": 0.0, "sim": 0.0, "sandbox": 0.0})

    def add_call(self, call: LmpCall) -> None:
        self.calls.append(call)
        self.timings["llm"] += call.seconds
        if self.recorder:
            self.recorder.log_code(call)


@dataclass
class EpisodeReport:
    closed: EpisodeClosed
    calls: list[LmpCall]
    executions: list[ExecuteReply] = field(default_factory=list)
    sandbox: SandboxResult | None = None
    timings: dict[str, float] = field(default_factory=dict)


class EpisodeRunner:
    def __init__(self, runtime: LmpRuntime, world: World, publish: Callable[[EventBase], None],
                 options: EpisodeOptions | None = None,
                 recorder_factory: Callable[[str], Recorder] | None = None):
        self.runtime = runtime
        self.world = world
        self.publish = publish
        self.options = options or EpisodeOptions()
        self.recorder_factory = recorder_factory
        #: Set when the planner stops: the running episode ends at its next step (model
        #: call, execute) as ``interrupted``; episodes run afterwards close at once.
        self.stopping = threading.Event()
        #: Set while an episode is past its model calls and sandbox, writing its recordings
        #: and its EpisodeClosed: a stop lets it finish rather than close it bare.
        self.finishing = threading.Event()
        #: what each recent episode's decision was about, for its decision curve
        self.decision_contexts = DecisionContexts()

    def check_stopping(self) -> None:
        if self.stopping.is_set():
            raise EpisodeInterrupted(STOPPING_REASON)

    def interrupted(self, task: TaskRequested, alpha: dict[str, float],
                    reason: str = STOPPING_REASON, publish: bool = True) -> EpisodeClosed:
        """The EpisodeClosed of a task the stop left unrun (or unfinished)."""
        closed = EpisodeClosed(source=SOURCE, episode_id=task.episode_id, user_id=task.user_id,
                               robot_id=task.robot_id, instruction=task.instruction,
                               success=False, alpha=dict(alpha), failure_mode=INTERRUPTED,
                               reason=reason)
        if publish:
            self.publish(closed)
        return closed

    # ------------------------------------------------------------------ steering
    def steered_lmps(self) -> set[str]:
        base = {DECISION_LMP} if self.options.steering_mode == "decision" else {"planner"}
        return base | set(self.options.extra_steered)

    def steering_for(self, lmp: str, alpha: dict[str, float]) -> Steering:
        if lmp not in self.steered_lmps() or not alpha:
            return Steering()
        layers = list(self.options.layers) if self.options.layers else None
        return Steering(alpha=dict(alpha), layers=layers)

    # ------------------------------------------------------------------ the episode
    def run(self, task: TaskRequested, alpha: dict[str, float]) -> EpisodeReport:
        if self.stopping.is_set():
            return EpisodeReport(closed=self.interrupted(task, alpha), calls=[])
        try:
            return self._run(task, alpha)
        finally:
            self.finishing.clear()

    def _run(self, task: TaskRequested, alpha: dict[str, float]) -> EpisodeReport:
        started = time.perf_counter()
        episode = task.episode_id
        take_lost = getattr(self.world, "take_lost", None)   # BusWorld: did the robot go away?
        if take_lost:
            take_lost()
        record = _EpisodeRecord(
            recorder=self.recorder_factory(episode) if self.recorder_factory else None)
        chosen: str | None = None
        failure_mode: str | None = None
        reason: str | None = None
        result: SandboxResult | None = None
        scene_name: str | None = None
        objects: list[str] = []
        listed: list[str] = []  # a failed reset still closes the episode
        attributes: list[str] = []
        plan_of_task: TaskPlan | None = None
        task_kind: str | None = None
        options: list[str] | None = None
        state: _SceneState | None = None
        decision_probs: dict[str, float] = {}
        if record.recorder:
            record.recorder.log_alpha(alpha)
        try:
            seed = task.scene_seed if task.scene_seed is not None else random.randrange(2**31)
            t = time.perf_counter()
            reset = self.world.reset(seed=seed, scene=task.scene or self.options.default_scene,
                                     episode_id=episode)
            # code LMPs see the scene file's order (what their prompts were written and
            # measured with); the decision sees the sim's seed-dependent listing
            objects = [o.name for o in reset.objects]
            listed = list(reset.listed) if sorted(reset.listed) == sorted(objects) else objects
            scene_name = reset.scene
            # what the request asks in this scene, checked before anything moves
            plan_of_task = resolve_task(task.instruction, reset, listed)
            task_kind = plan_of_task.kind
            options = plan_of_task.options
            attributes = ([plan_of_task.concept] if plan_of_task.concept
                          else scene_attributes(reset))
            if task.alpha_override is None and attributes:
                # A learned alpha steers where its concept decides something: a user's
                # safety alpha has no say over which snack is healthy.
                alpha = {c: a for c, a in alpha.items() if c in attributes}
            state = _SceneState(self.world, episode, objects,
                                frozenset(o.name for o in reset.objects if o.receptacle))
            state.observe()
            record.timings["sim"] += time.perf_counter() - t

            decision = None
            self.check_stopping()
            self.runtime.refresh_identity()
            if plan_of_task.receptacle is not None:   # the request named it: nothing to decide
                decision = chosen = plan_of_task.receptacle
                options = [chosen]
            elif self.options.steering_mode == "decision" or task_kind == PUT_INTO:
                call = self.runtime.decide(task.instruction, options,
                                           self.steering_for(DECISION_LMP, alpha),
                                           movable=plan_of_task.movable)
                call.ran = True
                record.add_call(call)
                decision = chosen = call.code
                decision_probs = dict(call.probabilities)
                self.decision_contexts.remember(task.instruction, options, task_kind,
                                                plan_of_task.movable)

            host = _Host(self, task, alpha, state, record)
            self.check_stopping()
            planner_call = self.runtime.code(
                "planner", task.instruction, objects, self.steering_for("planner", alpha),
                decision, slot_sequence=([plan_of_task.movable, decision]
                                         if plan_of_task.movable and decision else None))
            record.add_call(planner_call)
            if chosen is None and planner_call.slot_choices:
                chosen = planner_call.slot_choices[0]
            self.check_stopping()
            with Sandbox(self.runtime.policies, self.options.sandbox) as box:
                t = time.perf_counter()
                box.start(state.scene)
                record.timings["sandbox_start"] = time.perf_counter() - t
                result = box.run("planner", planner_call.code or "pass", host)
            record.timings["sandbox"] = result.child_seconds
            _mark_calls(record.calls, result)
            if not result.ok:
                failure_mode = _failure_mode(result)
                reason = f"{result.kind}: {result.error}"
        except Exception as e:  # sim/model down, planning bug: the episode closes with it
            failure_mode = failure_mode or ("bad_request" if _bad_input(task, e) else "error")
            reason = f"{type(e).__name__}: {e}"[:4000]

        self.finishing.set()   # cleared by run()
        executions = record.executions
        last = executions[-1] if executions else None
        placed_in = None
        if task_kind == PUT_INTO and plan_of_task is not None:
            grasped, placed_in, success, verdict = judge_put_into(plan_of_task, chosen,
                                                                  executions)
        else:
            grasped = last.holding if last else None
            lifted = bool(last and any(x.lifted and x.grasped_object == grasped
                                       for x in executions))
            success = bool(grasped is not None and lifted)
            verdict = (None if success else ("no_grasp" if grasped is None else "not_lifted",
                                             "the code ran but nothing was grasped and lifted"))
        success = bool(result and result.ok and success)
        if result and result.ok and not executions:
            failure_mode, reason = "no_execution", "the code never called execute()"
        elif result and result.ok and not success and verdict is not None:
            failure_mode = verdict[0]
            reason = reason or (last.reason if last and last.reason else verdict[1])
        lost = take_lost() if take_lost else None
        if lost and not success:
            # whatever step noticed it (reset, observe, execute inside the code), the cause
            # is the robot: the episode closes as failed, with why
            failure_mode, reason = ROBOT_LOST, lost
        if self.stopping.is_set() and not success:
            # whatever the step that was cut short said (a cancelled model call, code
            # whose execute() was refused), the cause is the stop
            failure_mode, reason = INTERRUPTED, STOPPING_REASON

        for call in record.calls:
            self.publish(_code_event(task, call))
        for event in record.plans:
            self.publish(event)
        closed = EpisodeClosed(
            source=SOURCE, episode_id=episode, user_id=task.user_id, robot_id=task.robot_id,
            instruction=task.instruction, chosen_object=chosen, grasped_object=grasped,
            success=success, alpha=dict(alpha), failure_mode=failure_mode,
            reason=(reason or None) and reason[:4000],
            scene=scene_name, objects=options if options is not None else listed,
            attributes=attributes, decision={o: round(p, 6) for o, p in decision_probs.items()},
            task_kind=task_kind, placed_in=placed_in)
        t = time.perf_counter()
        if record.recorder is not None and hasattr(record.recorder, "log_outcome"):
            record.recorder.log_outcome(closed, state.observation if state else None)
        recording = record.recorder.close() if record.recorder else None
        # The sim's file is finished before the episode closes: `ask` prints both.
        sim_recording = (self._close_world_episode(episode)
                         if scene_name is not None and not lost else None)
        record.timings["recordings"] = time.perf_counter() - t
        closed = closed.model_copy(update={
            "seconds": time.perf_counter() - started, "recording": recording,
            "recordings": [r for r in (recording, sim_recording) if r]})
        self.publish(closed)
        record.timings["total"] = closed.seconds
        return EpisodeReport(closed=closed, calls=record.calls, executions=record.executions,
                             sandbox=result, timings=record.timings)

    def _close_world_episode(self, episode: str) -> str | None:
        """The world's finished recording of the episode, or None (no such call, sim down
        or stopping: the episode closes anyway)."""
        close = getattr(self.world, "close_episode", None)
        if close is None:
            return None
        try:
            return close(episode)
        except Exception as e:
            log.warning("episode %s: the sim did not finish its recording (%s: %s)", episode,
                        type(e).__name__, e)
            return None


def _bad_input(task: TaskRequested, error: Exception) -> bool:
    """The task's own scene or alpha override was refused (by the sim or llm_steer), not
    a failure of the robot: `steerposer ask` exits 2 for it."""
    code = getattr(error, "code", None)
    return bool(code == "bad_task" or (code == "invalid_scene" and task.scene)
                or (code in ("unknown_concept", "alpha_out_of_range")
                    and task.alpha_override is not None))


def scene_attributes(reset: ResetReply) -> list[str]:
    """The numeric attributes the scene's objects carry (healthiness, eco, ...): the
    concepts a choice among them is about."""
    names = {k for o in reset.objects for k, v in o.attributes.items()
             if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return sorted(names)


class _SceneState:
    """The sim's latest observation, and its voxel-space summary for the sandbox child."""

    def __init__(self, world: World, episode: str, objects: list[str],
                 receptacles: frozenset[str] = frozenset()):
        self.world, self.episode, self.objects = world, episode, objects
        self.receptacles = receptacles
        self.observation: ObserveReply | None = None
        self.workspace: Workspace | None = None
        self.scene: dict[str, Any] = {}
        self.occupancy: dict[str, np.ndarray] = {}

    def observe(self) -> None:
        obs = self.world.observe(list(self.objects), max_points=0, include_occupancy=True,
                                 episode_id=self.episode)
        self.observation = obs
        ws = self.workspace = Workspace(obs.workspace.bounds_min, obs.workspace.bounds_max)
        objects = {}
        self.occupancy = {}
        for o in obs.objects:
            point = grasp_point(o, obs.table.top_z) if o.n_points else o.position
            objects[o.name] = {"position": list(ws.to_voxel(point)),
                               "aabb_min": list(ws.to_voxel(o.aabb_min)),
                               "aabb_max": list(ws.to_voxel(o.aabb_max))}
            grid = np.zeros((GRID, GRID, GRID), dtype=bool)
            if o.occupancy:
                idx = np.asarray(o.occupancy, dtype=int)
                grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
            self.occupancy[o.name] = grid
        self.scene = {"objects": objects,
                      "gripper": {"position": list(ws.to_voxel(obs.gripper.position))},
                      "workspace": {"low": list(ws.low), "high": list(ws.high)}}

    def _seen(self, name: str | None) -> ObjectObservation | None:
        """The latest observation of object ``name``, or None."""
        for o in self.observation.objects if self.observation and name else ():
            if o.name == name:
                return o
        return None

    def top(self, name: str | None) -> float | None:
        """The world z of an object's top (its bounding box), None when unknown."""
        o = self._seen(name)
        return float(o.aabb_max[2]) if o is not None else None

    def height(self, name: str | None) -> float:
        """How tall an object stands (metres, its bounding box); inf when unknown."""
        o = self._seen(name)
        return float(o.aabb_max[2] - o.aabb_min[2]) if o is not None else float("inf")

    def yaw(self, name: str | None) -> float:
        o = self._seen(name)
        return float(o.grasp_yaw) if o is not None and o.grasp_yaw is not None else 0.0


class _Host:
    """Answers the sandbox child: nested LMP code, and execute() = plan + sim."""

    def __init__(self, runner: EpisodeRunner, task: TaskRequested, alpha: dict[str, float],
                 state: _SceneState, record: _EpisodeRecord):
        self.runner, self.task, self.alpha = runner, task, alpha
        self.state, self.record = state, record

    def lmp_code(self, lmp: str, query: str) -> str:
        self.runner.check_stopping()
        call = self.runner.runtime.code(lmp, query, self.state.objects,
                                        self.runner.steering_for(lmp, self.alpha))
        self.record.add_call(call)
        if not call.code.strip():
            raise ValueError(f"the model wrote no usable code ({call.end_reason})")
        return call.code

    def execute(self, movable: str, maps: dict[str, np.ndarray]) -> dict:
        self.runner.check_stopping()
        state, options = self.state, self.runner.options
        assert state.observation is not None and state.workspace is not None, "observed first"
        t = time.perf_counter()
        held = state.observation.gripper.holding
        target = _target_object(maps["affordance"], state.scene["objects"])
        keep_clear = np.zeros((GRID, GRID, GRID), dtype=bool)
        for name, grid in state.occupancy.items():
            if name not in (target, held):
                keep_clear |= grid
        start = state.scene["gripper"]["position"]
        try:
            result = plan(start, maps, keep_clear, options.weights)
        except PlanningError as e:
            raise RuntimeError(f"planning failed: {e}") from None
        waypoints = to_world_waypoints(result, state.workspace)
        closes = not waypoints[-1].gripper_open
        rotation = "rotation" in maps
        tall = state.height(target)
        if rotation and closes and held is None and tall < options.side_grasp_min_height:
            log.info("episode %s: %s is %.3f m tall, too flat to grasp sideways: pointing down",
                     self.task.episode_id, target, tall)
            rotation = False
        if not rotation:
            turn = top_down_orientation(state.yaw(target if held is None else held))
            waypoints = [w.model_copy(update={"orientation": turn}) for w in waypoints]
        if closes and held is None:
            waypoints = _approach_from_above(waypoints, options.approach_height,
                                             options.descend_speed)
        rim = state.top(target) if target in state.receptacles else None
        if held is not None and rim is not None and not closes:
            # a held object let go at a receptacle is let go above its opening, and carried
            # there above its rim: seen on the default model, "drop it into the recycling
            # bin" aimed at "the center of the recycling bin", and the bottle hanging from
            # the gripper stopped against the bin's wall
            hanging = state.height(held)
            floor = rim + (hanging / 2 if math.isfinite(hanging) else 0.0) \
                + options.release_clearance
            last = len(waypoints) - 1
            # held until there (a gripper map open everywhere would drop it at the start)
            waypoints = [w.model_copy(update={
                "position": (w.position[0], w.position[1], max(w.position[2], floor)),
                "gripper_open": i == last}) for i, w in enumerate(waypoints)]
        planning = time.perf_counter() - t
        record = self.record
        record.timings["planning"] += planning
        record.plans.append(TrajectoryPlanned(
            source=SOURCE, episode_id=self.task.episode_id, user_id=self.task.user_id,
            robot_id=self.task.robot_id, target_object=target, waypoints=waypoints,
            planning_seconds=planning))
        if record.recorder:
            record.recorder.log_plan(len(record.plans) - 1, maps, result, state.workspace,
                                     waypoints)
        t = time.perf_counter()
        reply = self.runner.world.execute(waypoints, episode_id=self.task.episode_id)
        record.executions.append(reply)
        state.observe()
        record.timings["sim"] += time.perf_counter() - t
        if not reply.completed:
            raise RuntimeError(f"the robot did not complete the trajectory: "
                               f"{reply.failure}: {reply.reason}")
        return state.scene


def _approach_from_above(waypoints: list[Waypoint], height: float,
                         descend_speed: float) -> list[Waypoint]:
    """Keep the path until it is ``height`` above the grasp, then go straight down, slowly,
    arrive open and close there.

    Fingers that arrive sideways push the object away, and a fast descent overshoots into
    it; a slow vertical last stretch is how a top-down grasp is made."""
    goal = waypoints[-1]
    gx, gy, gz = goal.position
    # Nothing is held on the way to a grasp, so the gripper stays open until the target
    # (a gripper map that closes everywhere would otherwise close at the first waypoint).
    above = [w.model_copy(update={"gripper_open": True}) for w in waypoints[:-1]
             if w.position[2] >= gz + height]
    pre = goal.model_copy(update={"position": (gx, gy, gz + height), "gripper_open": True})
    arrive = goal.model_copy(update={"gripper_open": True, "speed": descend_speed})
    return above + [pre, arrive, goal.model_copy(update={"speed": descend_speed})]


def _target_object(affordance: np.ndarray, objects: dict) -> str | None:
    """The object whose grasp voxel is nearest the affordance peak (if within 3 cm-ish)."""
    peak = np.argwhere(affordance >= affordance.max() * 0.5)
    if len(peak) == 0 or not objects:
        return None
    centre = peak.mean(axis=0)
    best, distance = None, math.inf
    for name, record in objects.items():
        d = float(np.linalg.norm(np.asarray(record["position"]) - centre))
        if d < distance:
            best, distance = name, d
    return best if distance <= 6.0 else None


def _mark_calls(calls: list[LmpCall], result: SandboxResult) -> None:
    """ran/error per code call.

    Helper code is generated right before it runs, so when the program fails, the call
    it failed in is the last call of the LMP the child's error names ("lmp:<name> line
    N"), else the last call; every other call counts as run. A program refused by the
    checker ran nothing.
    """
    code_calls = [c for c in calls if c.lmp != DECISION_LMP]
    if result.ok:
        for c in code_calls:
            c.ran = True
        return
    if result.kind == "rejected":
        if code_calls:
            code_calls[-1].error = f"rejected: {result.error}"[:4000]
        return
    failing = next((c for c in reversed(code_calls) if f"lmp:{c.lmp} " in (result.error or "")),
                   code_calls[-1] if code_calls else None)
    for c in code_calls:
        c.ran = c is not failing
    if failing is not None:
        failing.error = f"{result.kind}: {result.error}"[:4000]


def _failure_mode(result: SandboxResult) -> str:
    if result.kind in ("timeout", "cpu", "memory"):
        return "sandbox_limit"
    if result.error and "not in the scene" in result.error:
        return "hallucinated_object"
    if result.error and ("planning failed" in result.error or "did not complete" in result.error):
        return "execution_failed"
    return "invalid_code"


def _code_event(task: TaskRequested, call: LmpCall) -> LmpCodeGenerated:
    return LmpCodeGenerated(
        source=SOURCE, episode_id=task.episode_id, user_id=task.user_id,
        robot_id=task.robot_id, lmp=call.lmp,
        prompt_id=call.prompt_id, query=call.query[:8000], code=call.code[:50_000],
        steering=call.steering, layers=call.layers, prompt_tokens=call.prompt_tokens,
        new_tokens=call.new_tokens, seconds=call.seconds, ran=call.ran,
        error=call.error, repairs=[r[:500] for r in call.repairs[:64]])
