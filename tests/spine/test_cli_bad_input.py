"""Every verb against bad input: a one-line message, the documented exit code, no
traceback, and nothing written (issue 13).

One table, run as real `python -m steerposer.cli` processes against a real router and a
real event_log (no other service: what needs one must say it is not running). No case
may load the model: the in-process fallback of generate/choose/vectors comes after the
argument checks, and the test fails if a case prints that it is loading the model.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tests.conftest import REPO

# {inputs}: a folder outside the data dir and the working dir, with bad input files.
CASES: list[tuple[list[str], int, str]] = [
    # spine (`bogus`, `replay --type nope`, `up --only nope`: tests/spine/test_cli.py)
    (["query", ""], 2, "must not be empty"),
    (["query", "select 1", "--max-rows", "-1"], 2, "--max-rows"),
    (["query", "select 1", "--max-rows", "lots"], 2, "whole number"),
    (["query", "x" * 20_001], 2, "at most 20000"),
    (["query", "delete from events"], 1, "only read queries"),
    (["query", "select * from nosuch"], 1, "nosuch"),
    (["status", "--timeout", "-1"], 2, "must be > 0"),
    (["health", "event_log", "--timeout", "0"], 2, "must be > 0"),
    (["health", "planner", "--timeout", "0.5"], 1, "planner is not alive"),
    (["replay", "--limit", "0"], 2, "--limit"),
    (["replay", "--user", "bad user!"], 2, "bad user"),
    (["replay", "--episode", "../x"], 2, "bad episode id"),
    (["replay", "--episode", "ep-nosuch"], 0, ""),        # no match is an answer
    # preferences
    (["rate", "ep-nosuch", "--user", "u", "--score", "like"], 1, "unknown episode"),
    (["rate", "bad id!", "--user", "u", "--score", "like"], 2, "bad episode id"),
    (["rate", "ep-x", "--user", "u", "--score", "7"], 2, "like/dislike"),
    (["rate", "ep-x", "--user", "u", "--score", "9", "--stars"], 2, "between 1 and 5"),
    (["rate", "ep-x", "--user", "u", "--score", "like", "--wait", "-1"], 2, "--wait"),
    (["ratings", "import", "--user", "u", "{inputs}"], 2, "is a directory"),
    (["ratings", "import", "--user", "u", "{inputs}/nope.json"], 2, "no such file"),
    (["ratings", "import", "--user", "u", "{inputs}/broken.json"], 2, "not JSON"),
    (["ratings", "import", "--user", "a/b", "{inputs}/broken.json"], 2, "bad user name"),
    (["alpha", "--user", "nosuch"], 1, "no alpha for user 'nosuch'"),
    (["alpha", "--user", "a/b"], 2, "bad user name"),
    (["alpha", "validate", "--user", "U", "--train-fraction", "2"], 2, "must be in (0, 1)"),
    (["alpha", "validate", "--user", "U", "--seed", "-1"], 2, "--seed"),
    (["alpha", "validate", "--user", "U"], 1, "calibrator is not running"),
    # llm_steer (not running: these must fail before the in-process fallback loads it)
    (["generate", "hi", "--max-new-tokens", "0"], 2, "--max-new-tokens"),
    (["generate", "hi", "--max-new-tokens", "100000"], 2, "--max-new-tokens"),
    (["generate", "hi", "--temperature", "-1"], 2, "--temperature"),
    (["generate", "hi", "--temperature", "nan"], 2, "finite"),
    (["generate", "hi", "--seed", "-1"], 2, "--seed"),
    (["generate", " "], 2, "must not be empty"),
    (["generate", "hi", "--alpha", "healthiness=9"], 2, "alpha_out_of_range"),
    (["generate", "hi", "--alpha", "../x=1"], 2, "not a concept name"),
    (["generate", "hi", "--alpha", "nonsense=1"], 2, "no steering vector for nonsense"),
    (["choose", "pick one", "--options", "apple"], 2, "at least two"),
    (["choose", "pick one", "--options", "a,b", "--alpha", "x=3"], 2, "alpha_out_of_range"),
    (["vectors", "train", "--concept", "../../x", "--dataset", "F"], 2, "bad concept"),
    (["vectors", "train", "--concept", "x", "--dataset", "{inputs}/nope.json"], 2,
     "does not exist"),
    (["vectors", "export", "--concept", "healthiness", "--out", "/nonexistent/x.gguf"], 2,
     "no directory /nonexistent"),
    (["vectors", "export", "--concept", "healthiness", "--out", "{inputs}"], 2,
     "is a directory"),
    (["vectors", "export", "--concept", "nonsense"], 2, "no vector 'nonsense'"),
    (["vectors", "export", "--concept", "../x"], 2, "bad concept"),
    # sim (not running)
    (["sim", "grasp", "apple", "--episode", "bad id!"], 2, "bad episode id"),
    (["sim", "reset", "--seed", "-1"], 2, "seed"),
    (["sim", "reset", "--episode", "../x"], 2, "bad episode id"),
    (["sim", "reset", "--scene", "nosuchscene"], 2, "unknown scene 'nosuchscene'"),
    (["sim", "observe", "apple", "--max-points", "-1"], 2, "--max-points"),
    (["sim", "observe", ""], 2, "1 to 128"),
    (["sim", "reset"], 1, "sim is not running"),
    # ask (no planner: bad arguments are refused before it is even looked for)
    (["ask", "--user", "u", "hi", "--scene", "nosuchscene"], 2, "unknown scene 'nosuchscene'"),
    (["ask", "--user", "u", "hi", "--scene", "../../etc/passwd"], 2, "not a path"),
    (["ask", "--user", "u", "hi", "--scene", "broken"], 2, "scene file"),
    (["ask", "--user", "u", "hi", "--alpha", "nonsense=1"], 2,
     "no steering vector for nonsense"),
    (["ask", "--user", "u", "hi", "--alpha", "healthiness=nope"], 2, "not a number"),
    (["ask", "--user", "u", "hi", "--seed", "-1"], 2, "--seed"),
    (["ask", "--user", "u", "hi", "--timeout", "0"], 2, "--timeout"),
    (["ask", "--user", "bad/name", "hi"], 2, "user_id"),
    (["ask", "--user", "u", ""], 2, "instruction"),
    (["ask", "--user", "u", "hi"], 1, "planner is not running"),
    (["ask", "--user", "u", "hi", "--robot", "r9"], 1, "no robot 'r9' on the bus"),
    (["ask", "--user", "u", "hi", "--robot", "R 9"], 2, "not a robot id"),
    (["sim", "reset", "--robot", "r9"], 1, "no robot 'r9' on the bus"),
    # eval / demo: refused before any service is started
    (["eval", "sweep", "--runs", "0"], 2, "at least 1"),
    (["eval", "sweep", "--alphas=5"], 2, "alphas must be in"),
    (["eval", "sweep", "--episode-timeout", "-1"], 2, "must be > 0"),
    (["eval", "report"], 2, "needs --from"),
    (["demo", "--seed", "-1"], 2, "--seed"),
    (["demo", "--instruction", ""], 2, "must not be empty"),
    (["demo", "--startup-timeout", "0"], 2, "must be > 0"),
]


def run(argv: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "steerposer.cli", *argv], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=60)


def tree(*roots: Path) -> set[str]:
    return {str(p) for root in roots for p in root.rglob("*")}


def events_in_log(bus) -> int:
    from schemas.log import STATUS_KEY, LogStatus, StatusRequest

    return bus.request(STATUS_KEY, StatusRequest(), LogStatus, timeout=10).events


def test_every_verb_refuses_bad_input_cleanly(bus, service, data_dir, tmp_path):
    service("event_log", alive="event_log", bus=bus)
    inputs, work = tmp_path / "inputs", tmp_path / "work"
    inputs.mkdir()
    work.mkdir()
    (inputs / "broken.json").write_text("{not json")
    (data_dir / "scenes").mkdir()
    (data_dir / "scenes" / "broken.json").write_text("[]")  # a scene file, but not a scene
    env = {**os.environ, "STEERPOSER_CLI_CONNECT_TIMEOUT": "3", "PYTHONPATH": str(REPO)}
    before_files, before_events = tree(data_dir, work, inputs), events_in_log(bus)

    argvs = [[a.replace("{inputs}", str(inputs)) for a in argv] for argv, _, _ in CASES]
    started = time.monotonic()
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda argv: run(argv, work, env), argvs))
    took = time.monotonic() - started

    failures = []
    for (argv, code, says), r in zip(CASES, results):
        err = r.stderr.strip()
        lines = err.splitlines()
        problems = []
        if "Traceback" in r.stdout + r.stderr:
            problems.append("a traceback")
        if r.returncode != code:
            problems.append(f"exit {r.returncode}, not {code}")
        if "loading the model" in err:
            problems.append("loaded the model")
        if code:
            if says not in err:
                problems.append(f"no {says!r} in the message")
            if r.stdout:
                problems.append("printed on stdout")
            # the message: one line; argparse adds its usage lines and a pointer to --help
            said = [line for line in lines if line.startswith("steerposer")]
            if len(said) != 1 or (not err.startswith("usage:") and len(lines) != 1):
                problems.append("not a one-line message")
        if problems:
            failures.append(f"{argv[:6]}: {', '.join(problems)}\n    stderr: {err[-600:]}")
    assert not failures, "\n".join(failures)

    assert events_in_log(bus) == before_events, "a refused command published an event"
    assert tree(data_dir, work, inputs) == before_files, "a refused command wrote files"
    print(f"{len(CASES)} cases in {took:.1f} s")


def test_alpha_json_has_one_shape_with_or_without_concept(bus, service):
    """`alpha --json` is {user_id, alpha: {concept: value}, concepts: [...]}, whether or
    not --concept narrows it (the event log's copy here: the calibrator is not running)."""
    from schemas.events import AlphaUpdated

    service("event_log", alive="event_log", bus=bus)
    for concept, alpha in (("healthiness", 1.25), ("eco", -0.5)):
        bus.publish(AlphaUpdated(source="calibrator", user_id="pat", concept=concept,
                                 alpha=alpha, n_ratings=4))
    assert bus.flush(10)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    every = run(["alpha", "--user", "pat", "--json"], REPO, env)
    one = run(["alpha", "--user", "pat", "--concept", "eco", "--json"], REPO, env)
    assert every.returncode == 0 and one.returncode == 0, (every.stderr, one.stderr)
    every, one = json.loads(every.stdout), json.loads(one.stdout)
    assert set(every) == set(one) and {"user_id", "alpha", "concepts"} <= set(one)
    assert every["user_id"] == one["user_id"] == "pat"
    assert every["alpha"] == {"healthiness": 1.25, "eco": -0.5}
    assert one["alpha"] == {"eco": -0.5}
    assert [c["concept"] for c in one["concepts"]] == ["eco"]
    assert one["concepts"][0]["n_ratings"] == 4 and "user" not in one["concepts"][0]


# --------------------------------------------------------------------------------------
# What only a service can check (a scene file only the sim sees, a vector only llm_steer
# has): the planner closes the episode as "bad_request" and `ask` exits 2.
# --------------------------------------------------------------------------------------
class _RefusingSim:
    def reset(self, seed=0, scene=None, episode_id=None):
        from spine.errors import RequestFailed
        raise RequestFailed("invalid_scene", f"unknown scene {scene!r}")


def test_the_planner_closes_a_refused_scene_as_bad_request():
    from schemas.events import TaskRequested
    from services.planner.episode import EpisodeRunner

    published = []
    runner = EpisodeRunner(None, _RefusingSim(), published.append)
    asked = runner.run(TaskRequested(source="cli", user_id="u", instruction="hi",
                                     scene="only_on_the_sim"), {}).closed
    assert asked.failure_mode == "bad_request" and "unknown scene" in asked.reason
    # the sim's own default scene failing is the sim's failure, not the user's input
    default = runner.run(TaskRequested(source="cli", user_id="u", instruction="hi"), {}).closed
    assert default.failure_mode == "error"
    assert published == [asked, default]


def test_ask_exits_2_when_the_planner_says_bad_request(bus):
    from schemas.events import EpisodeClosed, TaskRequested

    def refuse(task):  # a planner whose sim refused the task's scene
        bus.publish(EpisodeClosed(source="planner", episode_id=task.episode_id,
                                  user_id=task.user_id, instruction=task.instruction,
                                  success=False, failure_mode="bad_request",
                                  reason="RequestFailed: invalid_scene: unknown scene"))

    bus.subscribe([TaskRequested], refuse)
    bus.claim_robot("r1", "planner", settle=0.1)   # robot r1's planner, as ask sees it
    bus.declare_alive("planner")
    r = run(["ask", "--user", "u", "hi", "--timeout", "30"], REPO,  # no event_log to wait for
            {**os.environ, "PYTHONPATH": str(REPO), "STEERPOSER_CLI_FLUSH": "0.5"})
    assert r.returncode == 2 and not r.stdout, (r.returncode, r.stdout, r.stderr)
    assert "refused: RequestFailed: invalid_scene" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
