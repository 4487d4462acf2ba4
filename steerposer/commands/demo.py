"""``steerposer demo``: the main job on the embedded defaults, start to finish.

Starts every service (``steerposer up``) unless they are already running, teaches the
calibrator two demo users' tastes from their rated histories (hana: very healthy, otto:
junk food), asks "grab me a snack" for each, prints what the robot grabbed and with
which alpha, and says where the Rerun recordings and the event log are. What is not built
or not running is said plainly, and the demo does the rest.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from steerposer.cli_common import SERVICES, service_exists
from steerposer.cli_errors import CliError

REPO = Path(__file__).resolve().parents[2]
DEMO_USERS = {"hana": "very healthy", "otto": "loves junk food"}


def _cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "steerposer"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "steerposer.cli"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=timeout)


def _say(msg: str) -> None:
    print(f"demo: {msg}", flush=True)


def cmd_demo(args: argparse.Namespace) -> int:
    from rich.console import Console

    from spine.settings import CommonSettings
    from steerposer.stack import ServiceStack

    settings = CommonSettings()
    built = [s for s in SERVICES if service_exists(s)]
    missing = [s for s in SERVICES if s not in built]
    if missing:
        _say(f"not built yet: {', '.join(missing)} — the demo does what the rest can")
    _say(f"services: {', '.join(built)} on {settings.zenoh_router}; data in "
         f"{settings.data_dir.resolve()}")
    with ServiceStack(built, log_path=settings.path("demo-up.log"),
                      startup_timeout=args.startup_timeout, keep=args.keep, label="demo",
                      console=Console()):
        _say("all built services are alive")
        return _run_demo(args, built, settings)


def _run_demo(args, built, settings) -> int:
    results: dict[str, Any] = {}
    if "calibrator" in built:
        for user, taste in DEMO_USERS.items():
            r = _cli("ratings", "import", "--user", user,
                     str(REPO / "datasets" / "users" / f"{user}.json"))
            if r.returncode:
                raise CliError(f"importing {user}'s ratings failed: {r.stderr.strip()}", 1)
            _say(f"imported {user}'s rated history ({taste})")
        for user in DEMO_USERS:
            alpha = _wait_alpha(user, timeout=600)
            _say(f"{user}: learned healthiness alpha {alpha['alpha']:+.2f} from "
                 f"{alpha['n_ratings']} ratings")
    else:
        _say("calibrator not built: no alpha is learned; asking with alpha 0")
    if "planner" not in built:
        _say("planner not built: cannot ask the robot yet. The event log is at "
             f"{(settings.data_dir / 'log').resolve()}")
        return 0
    for user in DEMO_USERS:
        r = _cli("ask", "--user", user, args.instruction, "--json", "--seed", str(args.seed))
        if r.returncode:
            _say(f"ask for {user} failed: {r.stderr.strip()}")
            results[user] = None
            continue
        res = json.loads(r.stdout)
        results[user] = res
        grabbed = res.get("object") or "nothing"
        ok = "success" if res.get("success") else "failed"
        _say(f'{user} asked "{args.instruction}": the robot grabbed {grabbed} ({ok}); '
             f"alpha {res.get('alpha')}; episode {res['episode_id']}")
    rec = (settings.data_dir / "recordings").resolve()
    log_dir = (settings.data_dir / "log").resolve()
    print()
    for user, res in results.items():
        if res:
            files = sorted(rec.glob(f"{res['episode_id']}.*.rrd"))
            print(f"Rerun recording of {user}'s episode: "
                  f"{' '.join(str(f) for f in files) or '(none written)'}")
            if files:
                print(f"  view it: rerun {' '.join(str(f) for f in files)}")
    print(f"Event log: {log_dir} (Parquet under events/, DuckDB file steerposer.duckdb)")
    print('  query it: steerposer query "select type, count(*) from events group by 1"')
    return 0 if all(results.values()) else 1


def _wait_alpha(user: str, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    want = 2 * len(json.loads((REPO / "datasets" / "users" / f"{user}.json").read_text()))
    last = None
    while time.monotonic() < deadline:
        r = _cli("alpha", "--user", user, "--concept", "healthiness", "--json", timeout=60)
        if r.returncode == 0:
            last = next(iter(json.loads(r.stdout)["concepts"]), None)
            if last and last.get("n_ratings") == want:
                return last
        time.sleep(2.0)
    raise CliError(f"the calibrator did not learn {user}'s alpha in {timeout:.0f}s "
                   f"(last: {last})", 1)


def register(sub) -> None:
    p = sub.add_parser("demo", help="start everything, teach two users, ask for a snack",
                       description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    from steerposer.cli_args import non_empty, positive_seconds, seed

    # checked here: a bad value must not wait for every service to start
    p.add_argument("--instruction", type=non_empty, default="grab me a snack")
    p.add_argument("--seed", type=seed, default=7, help="scene seed")
    p.add_argument("--keep", action="store_true", help="leave the services running")
    p.add_argument("--startup-timeout", type=positive_seconds, default=1800.0)
    p.set_defaults(func=cmd_demo)
