"""``python -m examples.table_robot``: a scripted table behind the robot contract.

Serves ``steerposer/sim/{reset,observe,execute,close_episode}`` (schemas/sim.py), publishes an
OutcomeRecorded per execution, and declares the liveliness token ``steerposer/alive/sim``
once it serves: to the planner and the CLI it is "the sim". Run it instead of
``python -m services.sim``, never beside it (two servers of one key both answer and the
planner takes whichever reply comes first). docs/robot.md is the contract.
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading

from pydantic import ValidationError

from examples.table_robot.settings import TableRobotSettings
from examples.table_robot.table import ScriptedTable
from schemas.events import OutcomeRecorded, describe_validation_error
from schemas.sim import (
    CLOSE_EPISODE_KEY,
    EXECUTE_KEY,
    OBSERVE_KEY,
    RESET_KEY,
    CloseEpisodeReply,
    CloseEpisodeRequest,
    ExecuteReply,
    ExecuteRequest,
    ObserveReply,
    ObserveRequest,
    ResetReply,
    ResetRequest,
)
from spine.bus import Bus

SOURCE = "table_robot"           # the bus session's and the events' name
ALIVE = "sim"                    # the token the planner's side looks for
log = logging.getLogger("steerposer.table_robot")


class TableRobotService:
    def __init__(self, bus: Bus, table: ScriptedTable):
        self.bus, self.table = bus, table
        self._lock = threading.Lock()   # each key has its own worker thread

    def register(self) -> None:
        self.bus.serve(RESET_KEY, ResetRequest, self.reset)
        self.bus.serve(OBSERVE_KEY, ObserveRequest, self.observe)
        self.bus.serve(EXECUTE_KEY, ExecuteRequest, self.execute)
        self.bus.serve(CLOSE_EPISODE_KEY, CloseEpisodeRequest, self.close_episode)

    def close_episode(self, request: CloseEpisodeRequest) -> CloseEpisodeReply:
        # nothing recorded here; answering spares the planner the "anybody there?" wait
        return CloseEpisodeReply(episode_id=request.episode_id, recording=None)

    def reset(self, request: ResetRequest) -> ResetReply:
        with self._lock:
            return self.table.reset(request.seed, request.scene, request.episode_id)

    def observe(self, request: ObserveRequest) -> ObserveReply:
        with self._lock:
            return self.table.observe(request.names, request.max_points,
                                      request.include_occupancy)

    def execute(self, request: ExecuteRequest) -> ExecuteReply:
        with self._lock:
            reply = self.table.execute(request.waypoints, request.episode_id)
        event = OutcomeRecorded(source=SOURCE, episode_id=request.episode_id,
                                user_id=request.user_id, completed=reply.completed,
                                grasped_object=reply.grasped_object, lifted=reply.lifted,
                                reason=reply.reason, failure=reply.failure,
                                sim_seconds=reply.sim_seconds)
        self.bus.publish(event)          # durable: re-sent until the event log has it
        reply.outcome_event_id = event.event_id
        log.info("episode %s: completed=%s grasped=%s lifted=%s", request.episode_id,
                 reply.completed, reply.grasped_object, reply.lifted)
        return reply


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m examples.table_robot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene",
                    help="default scene (a <name>.json in STEERPOSER_TABLE_ROBOT_SCENES_DIR)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s table_robot %(levelname)s %(message)s")
    try:
        settings = TableRobotSettings(**({"default_scene": args.scene} if args.scene else {}))
    except ValidationError as e:
        print(f"table_robot: bad settings (STEERPOSER_TABLE_ROBOT_*): "
              f"{describe_validation_error(e)}", file=sys.stderr)
        return 2
    table = ScriptedTable(settings)
    try:
        table.reset(0)                   # a table from the start, so observe works at once
    except Exception as e:
        print(f"table_robot: {e}", file=sys.stderr)
        return 2
    bus = Bus.open(SOURCE, settings.common)
    TableRobotService(bus, table).register()
    bus.declare_alive(ALIVE)
    log.info("serving steerposer/sim/{reset,observe,execute} as 'sim' (scene %s)",
             settings.default_scene)
    bus.run_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
