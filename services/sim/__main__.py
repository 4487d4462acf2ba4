"""``python -m services.sim``: the PyBullet tabletop behind the bus.

Headless (PyBullet DIRECT) by default; ``--gui`` opens PyBullet's window. Every episode is
recorded to ``<data_dir>/recordings/<episode_id>.sim.rrd``; ``--serve`` also streams the
recordings to a local Rerun web viewer (bound to 127.0.0.1).
"""
from __future__ import annotations

import argparse
import logging
import sys
from typing import Any

from services.sim.recording import Recordings
from services.sim.service import SERVICE, SimService
from services.sim.settings import SimSettings
from services.sim.world import SimError, SimWorld
from spine.bus import Bus
from spine.errors import Conflict
from spine.recordings import WebViewer
from spine.settings import CommonSettings, settings_or_exit


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--gui", action="store_true", help="show PyBullet's GUI window")
    mode.add_argument("--headless", action="store_true",
                      help="no window (PyBullet DIRECT; the default)")
    ap.add_argument("--serve", action="store_true",
                    help="stream recordings to a Rerun web viewer on 127.0.0.1")
    ap.add_argument("--scene", help="default scene for resets that name none")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scene built at start")
    ap.add_argument("--no-record", action="store_true", help="write no Rerun recordings")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s sim %(levelname)s %(message)s")

    overrides: dict[str, Any] = {}
    if args.gui:
        overrides["gui"] = True
    if args.headless:
        overrides["gui"] = False
    if args.serve:
        overrides["serve"] = True
    if args.scene:
        overrides["default_scene"] = args.scene
    if args.no_record:
        overrides["record"] = False
    common = settings_or_exit("sim", CommonSettings)
    settings = settings_or_exit("sim", SimSettings, **overrides)
    robot = common.robot_id

    # --serve implies recording: the viewer shows the per-episode streams.
    viewer = WebViewer(settings.web_port) if settings.serve else None
    world = None
    try:
        if viewer is not None:
            print(f"sim: Rerun web viewer at {viewer.web_url}", flush=True)
        recordings = (Recordings(settings.common.data_dir, serve_url=viewer.url if viewer else None,
                                 robot_id=robot)
                      if settings.record or viewer else None)
        world = SimWorld(settings, recordings=recordings)
        try:
            world.reset(args.seed)  # a scene from the start, so observe works at once
        except SimError as e:
            print(f"sim: {e}", file=sys.stderr)
            return 2
        bus = Bus.open(SERVICE, common)
        try:  # before serving: a second sim of one robot id must not answer its requests
            bus.claim_robot(robot, SERVICE)
        except Conflict as e:
            print(f"sim: {e}", file=sys.stderr, flush=True)
            bus.close()
            return 1
        service = SimService(bus, world, robot)
        service.register()
        bus.declare_alive()
        logging.info("robot %s: serving steerposer/robots/%s/sim/{reset,observe,execute,"
                     "close_episode} (scene %s, %s)", robot, robot,
                     settings.default_scene, "GUI" if settings.gui else "headless")
        # on stop: the request in progress ends and the recording is finished before the
        # bus flushes its OutcomeRecorded events and closes; the world closes after
        bus.run_forever(on_stop=service.stop)
    finally:
        if world is not None:
            world.close()
        if viewer is not None:
            viewer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
