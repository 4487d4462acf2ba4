"""``python -m examples.table_robot``: a scripted table behind the robot contract.

Serves ``steerposer/robots/<robot>/sim/{reset,observe,execute,close_episode}``
(schemas/sim.py; the robot id is ``STEERPOSER_ROBOT_ID``, default r1), publishes an
OutcomeRecorded with that robot id per execution, claims the robot id
(``steerposer/alive/robots/<robot>/sim/...``: it exits 1 when a sim of that id already
serves) and declares ``steerposer/alive/sim`` once it serves: to the robot's planner and
the CLI it is the robot's sim. Run it instead of that robot's ``python -m services.sim``,
or beside the sims of other robot ids. docs/robot.md is the contract.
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
    CloseEpisodeReply,
    CloseEpisodeRequest,
    ExecuteReply,
    ExecuteRequest,
    ObserveReply,
    ObserveRequest,
    ResetReply,
    ResetRequest,
    sim_keys,
)
from spine.bus import Bus
from spine.errors import Conflict

SOURCE = "table_robot"           # the bus session's and the events' name
ALIVE = "sim"                    # the token the planner's side looks for
log = logging.getLogger("steerposer.table_robot")


class TableRobotService:
    def __init__(self, bus: Bus, table: ScriptedTable, robot_id: str = "r1"):
        self.bus, self.table = bus, table
        self.robot_id = robot_id
        self.keys = sim_keys(robot_id)
        self._lock = threading.Lock()   # each key has its own worker thread

    def register(self) -> None:
        self.bus.serve(self.keys.reset, ResetRequest, self.reset)
        self.bus.serve(self.keys.observe, ObserveRequest, self.observe)
        self.bus.serve(self.keys.execute, ExecuteRequest, self.execute)
        self.bus.serve(self.keys.close_episode, CloseEpisodeRequest, self.close_episode)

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
                                user_id=request.user_id, robot_id=self.robot_id,
                                completed=reply.completed,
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
    try:
        robot = settings.common.robot_id
    except ValidationError as e:
        print(f"table_robot: bad STEERPOSER_ROBOT_ID: {describe_validation_error(e)}",
              file=sys.stderr)
        return 2
    table = ScriptedTable(settings)
    try:
        table.reset(0)                   # a table from the start, so observe works at once
    except Exception as e:
        print(f"table_robot: {e}", file=sys.stderr)
        return 2
    bus = Bus.open(SOURCE, settings.common)
    try:  # before serving: one robot id, one sim
        bus.claim_robot(robot, ALIVE)
    except Conflict as e:
        print(f"table_robot: {e}", file=sys.stderr, flush=True)
        bus.close()
        return 1
    TableRobotService(bus, table, robot).register()
    bus.declare_alive(ALIVE)
    log.info("serving steerposer/robots/%s/sim/{reset,observe,execute,close_episode} as "
             "robot %s's sim (scene %s)", robot, robot, settings.default_scene)
    bus.run_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
