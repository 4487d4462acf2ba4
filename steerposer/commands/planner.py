"""CLI verb of the planner: ``steerposer ask --user NAME "..." [--alpha c=v] [--json]``.

Publishes a TaskRequested (durably, to the event log) and waits for the planner's
EpisodeClosed of that episode. The planner, llm_steer, sim and event_log must be running
(``steerposer up``).
"""
from __future__ import annotations

import argparse
import json
import queue
import time

from pydantic import ValidationError

from steerposer.cli_errors import CliError


def register(subparsers) -> None:
    p = subparsers.add_parser("ask", help="run one episode: the robot serves a request",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("instruction", help='what the user asks, e.g. "grab me a snack"')
    p.add_argument("--user", required=True, help="who asks (their alpha steers the choice)")
    p.add_argument("--alpha", action="append", metavar="CONCEPT=VALUE",
                   help="override the user's alpha for this episode (repeatable)")
    p.add_argument("--scene", help="sim scene name or file (default: the sim's)")
    p.add_argument("--seed", type=int, help="scene seed (default: random)")
    p.add_argument("--timeout", type=float, default=900.0,
                   help="seconds to wait for the episode (default 900: a CPU model is slow)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_ask)


def cmd_ask(args: argparse.Namespace) -> int:
    from schemas.events import EpisodeClosed, ErrorRaised, TaskRequested, describe_validation_error
    from steerposer.bus import Bus
    from steerposer.commands.llm import parse_alpha

    override = parse_alpha(args.alpha) if args.alpha else None
    try:
        task = TaskRequested(source="cli", user_id=args.user, instruction=args.instruction,
                             alpha_override=override, scene=args.scene, scene_seed=args.seed)
    except ValidationError as e:
        raise CliError(f"bad request: {describe_validation_error(e)}", 2) from None
    if args.timeout <= 0:
        raise CliError("--timeout must be positive", 2)

    bus = Bus.open("cli")
    try:
        if not bus.is_alive("planner", timeout=2.0):
            raise CliError("the planner is not running (start it: `steerposer up`)", 1)
        results: queue.Queue = queue.Queue()

        def on_event(event) -> None:
            if getattr(event, "episode_id", None) == task.episode_id:
                results.put(event)

        # Subscribe before publishing: pub/sub delivers only to live subscribers.
        bus.subscribe([EpisodeClosed, ErrorRaised], on_event)
        time.sleep(0.2)
        bus.publish(task)
        try:
            event = results.get(timeout=args.timeout)
        except queue.Empty:
            raise CliError(f"episode {task.episode_id} did not finish within {args.timeout:g} s", 1) from None
        bus.flush(timeout=5.0)
    finally:
        bus.close()
    if isinstance(event, ErrorRaised):
        raise CliError(f"episode {task.episode_id} failed: {event.message}", 1)
    out = {"episode_id": event.episode_id, "object": event.grasped_object,
           "success": event.success, "alpha": event.alpha, "chosen_object": event.chosen_object,
           "failure_mode": event.failure_mode, "reason": event.reason,
           "seconds": round(event.seconds, 2), "recording": event.recording}
    if args.json:
        print(json.dumps(out))
    else:
        alpha = ", ".join(f"{c}={v:+.2f}" for c, v in event.alpha.items()) or "none"
        verdict = "success" if event.success else f"failure ({event.failure_mode}: {event.reason})"
        print(f"{event.episode_id}: chose {event.chosen_object}, grasped {event.grasped_object} — "
              f"{verdict}; alpha {alpha}; {event.seconds:.1f} s")
        if event.recording:
            print(f"recording: {event.recording}")
    # The episode ran and its result is printed: a robot that failed is an answer, not a
    # CLI error (scripts read "success").
    return 0
