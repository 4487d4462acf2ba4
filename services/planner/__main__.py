"""``python -m services.planner``: VoxPoser-style LMPs on the bus.

Takes TaskRequested events, runs each as an episode (decision LMP, planner, composer and
helper LMPs through llm_steer; generated code in the sandbox; value maps -> path ->
waypoints to sim) and publishes LmpCodeGenerated, TrajectoryPlanned and EpisodeClosed.
Every episode is recorded to ``<data_dir>/recordings/<episode_id>.planner.rrd``;
``--serve`` also streams them to a Rerun web viewer on 127.0.0.1
(``STEERPOSER_PLANNER_WEB_PORT``, default 9091); ``--headless`` (the default) only
writes files.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

from services.planner.service import SERVICE, PlannerService  # noqa: E402
from services.planner.settings import PlannerSettings  # noqa: E402
from spine.bus import Bus  # noqa: E402
from spine.errors import Conflict  # noqa: E402
from spine.settings import CommonSettings, settings_or_exit  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.planner", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    view = ap.add_mutually_exclusive_group()
    view.add_argument("--headless", action="store_true", help="only write .rrd files (default)")
    view.add_argument("--serve", action="store_true",
                      help="also stream recordings to a Rerun web viewer on 127.0.0.1")
    ap.add_argument("--steering-mode", choices=["decision", "planner"],
                    help="steer a decision LMP (default) or the planner LMP itself")
    ap.add_argument("--no-record", action="store_true", help="write no Rerun recordings")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s planner %(levelname)s %(message)s")
    overrides = {}
    if args.steering_mode:
        overrides["steering_mode"] = args.steering_mode
    if args.no_record:
        overrides["record"] = False
    common = settings_or_exit("planner", CommonSettings)
    settings = settings_or_exit("planner", PlannerSettings, **overrides)
    robot = common.robot_id
    viewer = None
    if args.serve:
        # The sim's viewer process: the Rerun CLI bound to 127.0.0.1 (the SDK's own
        # servers bind every interface).
        from spine.recordings import WebViewer
        viewer = WebViewer(settings.web_port)
        print(f"planner: Rerun web viewer at {viewer.web_url}", flush=True)
    try:
        bus = Bus.open(SERVICE, common)
        try:  # before taking tasks: two planners of one robot would run its episodes twice
            bus.claim_robot(robot, SERVICE)
        except Conflict as e:
            print(f"planner: {e}", file=sys.stderr, flush=True)
            bus.close()
            return 1
        service = PlannerService(bus, settings, serve_url=viewer.url if viewer else None)
        service.start()
        bus.declare_alive()
        logging.info("planner of robot %s ready (steering %s, %d alpha(s) replayed)", robot,
                     settings.steering_mode, len(service.alphas))
        bus.run_forever(on_stop=service.stop)
    finally:
        if viewer is not None:
            viewer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
