"""CLI verb of the planner: ``steerposer ask --user NAME "..." [--robot R] [--alpha c=v]
[--json]``.

Publishes a TaskRequested for one robot (durably, to the event log) and waits for that
robot's planner's EpisodeClosed of the episode. The robot's planner and sim, llm_steer and
event_log must be running (``steerposer up [--robots N]``). Without ``--robot`` the task
goes to the first free robot (no episode running on it and none waiting), else to the
one with the fewest waiting.
"""
from __future__ import annotations

import argparse
import json
import os
import queue
import time

from pydantic import ValidationError

from steerposer.cli_args import positive_seconds, seed
from steerposer.cli_common import open_bus, require_robot, robot_id, robot_states
from steerposer.cli_errors import CliError

#: While it waits, `ask` checks the planner's liveliness this often (seconds).
PLANNER_POLL_SECONDS = 2.0


def register(subparsers) -> None:
    p = subparsers.add_parser("ask", help="run one episode: the robot serves a request",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("instruction", help='what the user asks, e.g. "grab me a snack"')
    p.add_argument("--user", required=True, help="who asks (their alpha steers the choice)")
    p.add_argument("--alpha", action="append", metavar="CONCEPT=VALUE",
                   help="override the user's alpha for this episode (repeatable)")
    p.add_argument("--robot", type=robot_id, help="the robot to serve it (default: the "
                   "first free one: no episode running or waiting on it)")
    p.add_argument("--scene", help="sim scene name: shipped (`steerposer sim scenes`) or "
                   "<data_dir>/scenes/<name>.json (default: the sim's)")
    p.add_argument("--seed", type=seed, help="scene seed (default: random)")
    p.add_argument("--timeout", type=positive_seconds, default=900.0,
                   help="seconds to wait for the episode (default 900: a CPU model is slow)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_ask)


def cmd_ask(args: argparse.Namespace) -> int:
    from schemas.events import EpisodeClosed, ErrorRaised, TaskRequested, describe_validation_error
    from steerposer.commands.llm import parse_alpha

    override = parse_alpha(args.alpha) if args.alpha else None
    try:
        task = TaskRequested(source="cli", user_id=args.user, instruction=args.instruction,
                             alpha_override=override, scene=args.scene, scene_seed=args.seed)
    except ValidationError as e:
        raise CliError(f"bad request: {describe_validation_error(e)}", 2) from None
    # Bad arguments are refused before TaskRequested is published: a published task is
    # an episode in the log for good, even one that could never run.
    if args.scene is not None:
        check_scene(args.scene)

    bus = open_bus("cli")
    try:
        results: queue.Queue = queue.Queue()

        def on_event(event) -> None:
            if getattr(event, "episode_id", None) == task.episode_id:
                results.put(event)

        # Subscribe before publishing: pub/sub delivers only to live subscribers. The
        # subscription gets 0.2 s to reach the router, while the robot is picked.
        bus.subscribe([EpisodeClosed, ErrorRaised], on_event)
        subscribed = time.monotonic()
        if override:
            check_concepts(bus, override)
        robot = args.robot or pick_robot(bus)
        require_robot(bus, robot, "planner")
        task = task.model_copy(update={"robot_id": robot})
        time.sleep(max(0.0, subscribed + 0.2 - time.monotonic()))
        bus.publish(task)
        event = wait_for_episode(bus, results, task.episode_id, args.timeout, robot)
        bus.flush(timeout=float(os.environ.get("STEERPOSER_CLI_FLUSH", "5")))
    finally:
        bus.close()
    if isinstance(event, ErrorRaised):
        raise CliError(f"episode {task.episode_id} failed: {event.message}", 1)
    if event.failure_mode == "bad_request":  # what only the sim or llm_steer could check
        raise CliError(f"episode {task.episode_id} refused: {event.reason}", 2)
    # Both files are complete once the episode is closed (the sim finishes its own
    # first); one viewer shows them as one recording (same recording id).
    from shlex import join as shell_join

    recordings = list(event.recordings) or ([event.recording] if event.recording else [])
    view = shell_join(["rerun", *recordings]) if recordings else None
    out = {"episode_id": event.episode_id, "robot": event.robot_id,
           "object": event.grasped_object,
           "success": event.success, "alpha": event.alpha, "chosen_object": event.chosen_object,
           "failure_mode": event.failure_mode, "reason": event.reason,
           "seconds": round(event.seconds, 2), "recording": event.recording,
           "recordings": recordings, "view": view, "task": event.task_kind,
           "placed_in": event.placed_in}
    if args.json:
        print(json.dumps(out))
    else:
        alpha = ", ".join(f"{c}={v:+.2f}" for c, v in event.alpha.items()) or "none"
        verdict = "success" if event.success else f"failure ({event.failure_mode}: {event.reason})"
        placed = (f", put it into {event.placed_in or 'no receptacle'}"
                  if event.task_kind == "put_into" else "")
        print(f"{event.episode_id} on {event.robot_id}: chose {event.chosen_object}, "
              f"grasped {event.grasped_object}"
              f"{placed} — {verdict}; alpha {alpha}; {event.seconds:.1f} s")
        for path in recordings:
            print(f"recording: {path}")
        if view:
            print(f"view: {view}")
    # The episode ran and its result is printed: a robot that failed is an answer, not a
    # CLI error (scripts read "success").
    return 0


def pick_robot(bus) -> str:
    """The first free robot (by id: no episode running on it, none waiting, and no other
    `ask` holding it), else the one with the fewest tasks running, waiting and reserved;
    CliError when no robot's planner runs.

    A free robot is reserved for this call (:meth:`Bus.reserve_robot`, held until the
    call's bus closes): two `ask`s at the same moment would both see robot r1 free, and
    the second would wait in r1's queue while r2 idles."""
    robots = [r for r, roles in bus.robots(timeout=1.0).items() if "planner" in roles]
    if not robots:
        raise CliError("the planner is not running: no robot is on the bus (start them: "
                       "`steerposer up`)", 1)
    if len(robots) == 1:
        return robots[0]       # nothing to choose, so nothing to reserve against others
    states = robot_states(bus, robots)
    answering = {r: s for r, s in states.items() if s is not None}
    if not answering:
        return robots[0]
    reserved = bus.robot_reservations()
    for robot in (r for r, s in answering.items() if s.free and not reserved.get(r)):
        if bus.reserve_robot(robot):
            return robot
        reserved[robot] = reserved.get(robot, 0) + 1    # another ask took it meanwhile

    def load(robot: str) -> tuple[int, str]:   # tasks running, waiting and on their way
        state = answering[robot]
        return state.queued + (state.episode_id is not None) + reserved.get(robot, 0), robot

    return min(answering, key=load)


def wait_for_episode(bus, results: queue.Queue, episode_id: str, timeout: float,
                     robot: str = "r1"):
    """The episode's EpisodeClosed (or ErrorRaised); CliError when the timeout passes or
    the robot's planner goes away (`up` stopped, a crash): then the episode never closes."""
    deadline = time.monotonic() + timeout
    missed = 0
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise CliError(f"episode {episode_id} did not finish within {timeout:g} s", 1)
        try:
            return results.get(timeout=min(left, PLANNER_POLL_SECONDS))
        except queue.Empty:
            pass
        # two misses in a row: a loaded machine can miss one liveliness reply
        alive = "planner" in bus.robots(timeout=1.0).get(robot, set())
        missed = 0 if alive else missed + 1
        if missed >= 2:
            try:  # closed just before it went away
                return results.get_nowait()
            except queue.Empty:
                raise CliError(f"episode {episode_id}: the planner stopped before the episode "
                               f"closed on robot {robot}; it will not finish (ask again once "
                               "`steerposer status` shows the robot alive)", 1) from None


def check_scene(scene: str) -> None:
    """Refuse a scene the sim would refuse: a path, or a name it has no file for (the CLI
    sees the sim's scene files: shipped ones, and <data_dir>/scenes/ which they share)."""
    from services.sim.scene import is_scene_name, list_scenes, load_scene
    from spine.settings import CommonSettings

    scenes_dir = CommonSettings().data_dir / "scenes"
    if not is_scene_name(scene):
        raise CliError(f"--scene {scene!r}: give a scene name, not a path (the sim reads no "
                       f"paths sent over the bus); put the file in {scenes_dir}/", 2)
    known = list_scenes([scenes_dir])
    if scene not in known:
        raise CliError(f"--scene: unknown scene {scene!r}; known: {', '.join(known)} "
                       f"(shipped, or {scenes_dir}/<name>.json)", 2)
    try:  # a file that is there but broken
        load_scene(scene, extra_dirs=[scenes_dir])
    except ValueError as e:  # SceneError: unknown name, unreadable or invalid file
        raise CliError(f"--scene: {e}", 2) from None


def check_concepts(bus, alpha: dict[str, float]) -> None:
    """Refuse --alpha concepts without a steering vector: llm_steer's list, or (when it
    does not answer) the built-in concepts and <data_dir>/vectors/."""
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest
    from spine.errors import RequestFailed, Unavailable
    from steerposer.commands.llm import local_concepts

    try:
        reply = bus.request(KEY_VECTORS, VectorsRequest(), VectorsReply, timeout=10, grace=0.5)
        known = {v.concept for v in reply.vectors}
    except (Unavailable, RequestFailed, TimeoutError):
        known = local_concepts()
    unknown = sorted(set(alpha) - known)
    if unknown:
        raise CliError(f"--alpha: no steering vector for {', '.join(unknown)}; known: "
                       f"{', '.join(sorted(known)) or 'none yet'}", 2)
