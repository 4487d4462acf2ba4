"""No CLI verb waits for ever (issue 13): a router that does not answer, and a planner
that goes away while `ask` waits for its episode."""
from __future__ import annotations

import json
import os
import queue
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from tests.conftest import REPO

CONNECT_TIMEOUT = 1.0
#: process start, the connect timeout, a little slack on a loaded 2-core machine
WITHIN = CONNECT_TIMEOUT + 6.0

# every verb that talks to the bus; generate falls back to the in-process model, whose
# argument check then refuses the unknown concept (before loading anything)
VERBS = [
    (["status"], 1), (["health", "event_log"], 1), (["query", "select 1"], 1), (["replay"], 1),
    (["rate", "ep-x", "--user", "u", "--score", "like"], 1),
    (["ratings", "import", "--user", "u", str(REPO / "datasets" / "users" / "hana.json")], 1),
    (["alpha", "--user", "u"], 1), (["alpha", "validate", "--user", "u"], 1),
    (["ask", "--user", "u", "grab me a snack"], 1),
    (["sim", "reset"], 1), (["sim", "observe", "apple"], 1), (["sim", "grasp", "apple"], 1),
    (["eval", "sweep", "--no-start"], 1),
    (["generate", "hi", "--alpha", "nonsense=1"], 2),
]


def cli(argv, env, **kw):
    return subprocess.run([sys.executable, "-m", "steerposer.cli", *argv], env=env, cwd=REPO,
                          capture_output=True, text=True, **kw)


def test_every_verb_gives_up_when_the_router_does_not_answer(data_dir):
    # A port that accepts TCP and never speaks Zenoh: harder than a closed port (a plain
    # connect probe says "up"), and what a wedged router or a wrong service looks like.
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(64)
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": f"tcp/127.0.0.1:{silent.getsockname()[1]}",
           "STEERPOSER_CLI_CONNECT_TIMEOUT": str(CONNECT_TIMEOUT)}

    def timed(argv):
        t = time.monotonic()
        r = cli(argv, env, timeout=60)
        return r, time.monotonic() - t

    try:
        with ThreadPoolExecutor(max_workers=8) as pool:  # they mostly wait
            results = list(pool.map(timed, [argv for argv, _ in VERBS] + [["status", "--json"]]))
        status_json, _ = results.pop()
    finally:
        silent.close()

    bad = []
    for (argv, code), (r, took) in zip(VERBS, results):
        lines = r.stderr.strip().splitlines()
        if (r.returncode != code or took > WITHIN or len(lines) != 1 or "Traceback" in r.stderr
                or (code == 1 and "cannot reach the Zenoh router" not in r.stderr)):
            bad.append(f"{argv[:3]}: exit {r.returncode} after {took:.1f} s: {r.stderr[-300:]}")
    assert not bad, "\n".join(bad)
    # --json keeps its shape for scripts: every service down, and why
    assert status_json.returncode == 1
    out = json.loads(status_json.stdout)
    assert set(out["services"].values()) == {"down"} and out["event_log"] is None
    # the same keys as when the router answers, so `jq .llm_steer` works either way
    assert out["robots"] == {} and out["llm_steer"] is None and out["up"] is None
    assert "cannot reach the Zenoh router" in out["error"]


def test_ask_fails_when_the_planner_goes_away_mid_episode(zenoh_router):
    from schemas.events import TaskRequested
    from spine.bus import Bus

    planner = Bus.open("planner", durable=False)   # alive, takes the task, never answers
    tasks: queue.Queue = queue.Queue()
    planner.subscribe([TaskRequested], tasks.put)
    planner.claim_robot("r1", "planner", settle=0.1)   # robot r1's planner, as ask sees it
    planner.declare_alive()
    ask = subprocess.Popen([sys.executable, "-m", "steerposer.cli", "ask", "--user", "sammy",
                            "grab me a snack"], env=os.environ.copy(), cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        task = tasks.get(timeout=30)
        time.sleep(0.5)
        assert ask.poll() is None, ask.communicate()   # it waits for the episode
        planner.close()                                # the planner goes (its token too)
        gone = time.monotonic()
        out, err = ask.communicate(timeout=30)
        took = time.monotonic() - gone
    finally:
        planner.close()
        if ask.poll() is None:
            ask.kill()
    assert ask.returncode == 1, (out, err)
    assert f"episode {task.episode_id}: the planner stopped" in err and not out
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert took < 10, took   # two missed liveliness polls, not the 900 s timeout
