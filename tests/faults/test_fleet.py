"""A fleet of robots on one bus (issue 17): robot ids, and what goes wrong with them.

- fast: old events without a robot id read as the default robot; two robots claiming one
  id (the scripted table robot, real processes on a real router): the second exits 1
  saying so, the first keeps serving, another id starts beside it; `ask` picks the first
  free robot;
- slow: two robots (a PyBullet sim and a planner each) beside one event_log, llm_steer
  on the real default model and calibrator: episodes on both at once, a rating of robot
  r2's episode steers robot r1's next one, a second sim claiming r2 is refused, and r2's
  sim killed mid-episode closes that episode as robot_lost while r1 goes on.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from schemas.events import DEFAULT_ROBOT, EventError, parse_event
from tests.conftest import REPO


def test_old_events_without_a_robot_id_read_as_the_default_robot():
    old = {"type": "episode_closed", "event_id": "e" * 16, "ts": "2026-12-01T10:00:00Z",
           "source": "planner", "episode_id": "ep-old", "user_id": "u", "instruction": "hi",
           "success": True}
    assert parse_event(json.dumps(old)).robot_id == DEFAULT_ROBOT == "r1"
    task = {"type": "task_requested", "event_id": "t" * 16, "ts": "2026-12-01T10:00:00Z",
            "source": "cli", "episode_id": "ep-old", "user_id": "u", "instruction": "hi"}
    assert parse_event(json.dumps({**task, "robot_id": "r2"})).robot_id == "r2"
    for bad in ("R2", "r/2", "", "r" * 33):
        with pytest.raises(EventError, match="robot_id"):
            parse_event(json.dumps({**task, "robot_id": bad}))


def _wait(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what} after {timeout} s")


def test_a_second_robot_claiming_a_taken_id_exits_1_and_the_first_keeps_serving(bus, service):
    from schemas.sim import ObserveReply, ObserveRequest, sim_keys

    first = service("examples.table_robot", env={"STEERPOSER_ROBOT_ID": "r7"})
    _wait(lambda: "sim" in bus.robots().get("r7", set()), 60, "robot r7 never claimed")
    second = service("examples.table_robot", env={"STEERPOSER_ROBOT_ID": "r7"})
    assert second.proc.wait(30) == 1, second.output()[-2000:]
    assert "robot id 'r7' is taken" in second.output(), second.output()[-2000:]
    assert "STEERPOSER_ROBOT_ID" in second.output()
    # the first still serves its keys, alone
    assert first.alive
    seen = bus.request(sim_keys("r7").observe, ObserveRequest(names=["apple"]), ObserveReply)
    assert seen.objects[0].name == "apple"
    # another id serves beside it; an id that is no id is refused at start
    service("examples.table_robot", env={"STEERPOSER_ROBOT_ID": "r8"})
    _wait(lambda: set(bus.robots()) >= {"r7", "r8"}, 60, "robot r8 never claimed")
    # a robot's healthcheck (compose) asks for its own claim, not any robot's `sim` token
    healthy = _cli("health", "sim", "--robot", "r8", timeout=60)
    assert healthy.returncode == 0 and "robot r8's sim is alive" in healthy.stdout, healthy.stderr
    absent = _cli("health", "sim", "--robot", "r9", timeout=60)
    assert absent.returncode == 1 and "robot r9's sim is not alive" in absent.stderr
    bad = service("examples.table_robot", env={"STEERPOSER_ROBOT_ID": "Robot 1"})
    assert bad.proc.wait(30) == 2 and "STEERPOSER_ROBOT_ID" in bad.output()


def test_ask_picks_the_first_free_robot_else_the_least_busy():
    """The rule of `ask` without --robot (a stand-in bus: the rule only)."""
    from schemas.planner import PlannerState
    from steerposer.cli_errors import CliError
    from steerposer.commands.planner import pick_robot

    class Fleet:
        def __init__(self, states, reserved=None):
            self.states, self.reserved = states, dict(reserved or {})

        def robots(self, timeout=1.0):
            return {r: {"sim", "planner"} for r in self.states}

        def request(self, key, request, model, **kw):
            return self.states[key.split("/")[2]]

        def robot_reservations(self, timeout=1.0):
            return dict(self.reserved)

        def reserve_robot(self, robot):
            self.reserved[robot] = self.reserved.get(robot, 0) + 1
            return True

    busy = PlannerState(robot_id="r1", episode_id="ep-a", user_id="u", queued=0)
    free = PlannerState(robot_id="r2")
    fleet = Fleet({"r1": busy, "r2": free, "r3": PlannerState(robot_id="r3")})
    assert pick_robot(fleet) == "r2"
    assert pick_robot(fleet) == "r3"            # r2 is reserved by the first call now
    assert pick_robot(fleet) == "r1"   # one task on or coming to each: the first by id
    assert pick_robot(Fleet({"r1": busy.model_copy(update={"queued": 2}),
                             "r2": busy.model_copy(update={"robot_id": "r2"})})) == "r2"
    with pytest.raises(CliError, match="planner is not running"):
        pick_robot(Fleet({}))
    # one robot: nothing to choose, so no reservation (and its 0.2 s settle) is taken
    alone = Fleet({"r1": busy})
    assert pick_robot(alone) == "r1" and alone.reserved == {}


def test_two_asks_at_the_same_moment_pick_two_free_robots(zenoh_router):
    """Real sessions: two stand-in planners, both free; two `ask`s pick at once, in
    threads, each on its own bus, and get a robot each (both got r1 before)."""
    import threading

    from schemas.planner import PlannerState, PlannerStateRequest, planner_state_key
    from spine.bus import Bus
    from steerposer.commands.planner import pick_robot

    planners = []
    for robot in ("r1", "r2"):
        pb = Bus.open(f"planner-{robot}", durable=False)
        pb.claim_robot(robot, "planner", settle=0.2)
        pb.serve(planner_state_key(robot), PlannerStateRequest,
                 lambda _req, robot=robot: PlannerState(robot_id=robot))
        planners.append(pb)
    try:
        for _round in range(3):
            asks = [Bus.open("cli", durable=False) for _ in range(2)]
            picked: list[str] = []
            start = threading.Barrier(2)

            def ask(bus, start, picked):
                start.wait()
                picked.append(pick_robot(bus))

            threads = [threading.Thread(target=ask, args=(b, start, picked)) for b in asks]
            for t in threads:
                t.start()
            for t in threads:
                t.join(30)
            assert sorted(picked) == ["r1", "r2"], picked
            for b in asks:   # the asks end: their reservations go with their sessions
                b.close()
        with Bus.open("cli", durable=False) as later:
            _wait(lambda: later.robot_reservations() == {}, 10, "reservations outlived asks")
            assert pick_robot(later) == "r1"
    finally:
        for pb in planners:
            pb.close()


# --------------------------------------------------------------------------------------
# two robots, end to end
# --------------------------------------------------------------------------------------
def _cli(*argv: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "steerposer.cli", *argv], cwd=REPO,
                          env=os.environ.copy(), capture_output=True, text=True,
                          timeout=timeout)


def _ask(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "steerposer.cli", "ask", *argv, "--json"],
                            cwd=REPO, env=os.environ.copy(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen, timeout: float = 600) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, (out, err[-3000:])
    return json.loads(out)


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_two_robots_share_one_stack_and_one_users_alpha(bus, service, data_dir, steer_engine,
                                                        model_cache_dir):
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest
    from schemas.planner import PlannerState, PlannerStateRequest, planner_state_key

    started = time.monotonic()
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    llm_env = {"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
               "STEERPOSER_LLM_TRAIN_ON_START": "false"}
    service("event_log", alive="event_log", bus=bus)
    service("services.llm_steer", env=llm_env)           # loads while the rest start
    sims = {r: service("services.sim", env={"STEERPOSER_ROBOT_ID": r}) for r in ("r1", "r2")}
    for r in ("r1", "r2"):
        # r2's planner gives up on a sim that does not answer within 20 s
        service("services.planner", env={"STEERPOSER_ROBOT_ID": r,
                                         "STEERPOSER_PLANNER_SIM_TIMEOUT": "20"})
    service("services.calibrator")
    _wait(lambda: bus.robots() == {"r1": {"sim", "planner"}, "r2": {"sim", "planner"}}, 300,
          f"the robots never came up: {bus.robots()}")
    _wait(lambda: {"llm_steer", "calibrator"} <= set(bus.alive_services()), 600,
          "llm_steer and the calibrator never came up")
    up_at = time.monotonic()

    status = _cli("status", "--json")
    robots = json.loads(status.stdout)["robots"]
    assert set(robots) == {"r1", "r2"}, status.stdout
    assert all(v["sim"] == v["planner"] == "alive" and v["doing"].startswith("idle")
               for v in robots.values()), robots

    # a second sim claiming r2 is refused; r2's own keeps serving
    twin = service("services.sim", env={"STEERPOSER_ROBOT_ID": "r2"})
    assert twin.proc.wait(60) == 1 and "robot id 'r2' is taken" in twin.output()
    assert sims["r2"].alive

    # both robots at once, for one user with no alpha yet
    user = "fleet-user"
    asks = {r: _ask("--user", user, "grab me a snack", "--seed", "3", "--robot", r)
            for r in ("r1", "r2")}
    first = {r: _result(p) for r, p in asks.items()}
    for r, res in first.items():
        assert res["success"] and res["robot"] == r and res["alpha"] == {}, res
    sql = ("select episode_id, type, payload->>'$.robot_id' robot from events where "
           f"episode_id in ('{first['r1']['episode_id']}', '{first['r2']['episode_id']}') and "
           "type in ('task_requested', 'trajectory_planned', 'outcome_recorded', "
           "'episode_closed')")

    def logged():   # the log stores in batches: the last events may be a moment behind
        rows = bus.request(QUERY_KEY, QueryRequest(sql=sql), QueryReply, timeout=30).rows
        return rows if sum(1 for row in rows if row[1] == "episode_closed") == 2 else None

    rows = _wait(logged, 30, "the episodes' events never reached the log")
    by_episode = {res["episode_id"]: r for r, res in first.items()}
    assert {row[1] for row in rows} == {"task_requested", "trajectory_planned",
                                        "outcome_recorded", "episode_closed"}, rows
    assert all(row[2] == by_episode[row[0]] for row in rows), rows
    both_at = time.monotonic()

    # status says what llm_steer serves and what it did: the two decisions' rows
    served = json.loads(_cli("status", "--json").stdout)["llm_steer"]
    assert served["model_id"].startswith("SmolLM2-135M-Instruct"), served
    assert "healthiness" in served["vectors"], served       # the vector it was given
    rows_seen = served["choice_rows"]
    assert rows_seen["computed"] + rows_seen["store"] + rows_seen["memory"] > 0, served
    assert served["requests"].get("choose", 0) + served["requests"].get("choose_batch", 0) > 0
    text = _cli("status")
    assert text.returncode == 0 and "llm_steer: SmolLM2-135M-Instruct" in text.stdout, text

    # the user dislikes what robot r2 brought: robot r1 is steered by it next
    rated = _cli("rate", first["r2"]["episode_id"], "--user", user, "--score", "dislike",
                 "--json", "--wait", "120")
    assert rated.returncode == 0, rated.stderr[-2000:]
    learned = json.loads(rated.stdout)["alpha"]
    assert learned and all(v != 0 for v in learned.values()), rated.stdout
    after = _result(_ask("--user", user, "grab me a snack", "--seed", "3", "--robot", "r1"))
    assert after["robot"] == "r1" and after["alpha"] == learned, (after, learned)
    assert after["chosen_object"] != first["r2"]["chosen_object"], (after, first)
    rated_at = time.monotonic()

    # robot r2's sim dies mid-episode: that episode closes as failed, with why; r1 goes on
    doomed = _ask("--user", "other-user", "grab me a snack", "--seed", "3", "--robot", "r2")

    def running() -> bool:
        state = bus.request(planner_state_key("r2"), PlannerStateRequest(), PlannerState,
                            timeout=5)
        return state.episode_id is not None

    _wait(running, 120, "robot r2 never started the episode")
    sims["r2"].kill9()
    killed = time.monotonic()
    survivor = _ask("--user", user, "grab me a snack", "--seed", "3", "--robot", "r1")
    lost = _result(doomed)
    lost_after = time.monotonic() - killed
    assert not lost["success"] and lost["failure_mode"] == "robot_lost", lost
    assert "robot r2's sim stopped answering" in lost["reason"], lost
    assert _result(survivor)["success"]
    assert "planner" in bus.robots().get("r2", set()) and "sim" not in bus.robots()["r2"]
    print(f"fleet: stack up {up_at - started:.0f} s, two robots at once "
          f"{both_at - up_at:.0f} s, rating -> other robot {rated_at - both_at:.0f} s, "
          f"lost robot's episode closed {lost_after:.1f} s after the kill")
