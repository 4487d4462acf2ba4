"""The robot contract (docs/robot.md) proven by something other than the PyBullet sim:
examples/table_robot, a scripted table with no physics, serves
``steerposer/robots/r1/sim/{reset,observe,execute}``.

- fast: the table's own rules (grasp inside the box, across the narrow side; refusals,
  error replies) and the planner's episode on it in process with the scripted oracle
  model;
- slow: ``steerposer ask`` end to end on a loopback router, with event_log, llm_steer on
  the real default model, the real planner, and the table robot instead of the sim.
"""
from __future__ import annotations

import json
import math
import time

import pytest

from examples.table_robot.table import ScriptedTable
from schemas.events import TaskRequested, Waypoint
from schemas.sim import OBSERVE_KEY, ObserveReply, ObserveRequest
from spine.errors import RequestFailed, ServiceError

SNACKS = {"apple", "chocolate", "granola", "pasta"}


def _down(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), math.sin(yaw / 2), 0.0, 0.0)


def _grasp(table: ScriptedTable, name: str, yaw_offset: float = 0.0) -> list[Waypoint]:
    seen = table.observe([name], max_points=0).objects[0]
    x = (seen.aabb_min[0] + seen.aabb_max[0]) / 2
    y = (seen.aabb_min[1] + seen.aabb_max[1]) / 2
    z = max(seen.aabb_max[2] / 2, seen.aabb_max[2] - 0.025)
    q = _down((seen.grasp_yaw or 0.0) + yaw_offset)
    return [Waypoint(position=(x, y, z + 0.1), orientation=q),
            Waypoint(position=(x, y, z), orientation=q),
            Waypoint(position=(x, y, z), orientation=q, gripper_open=False),
            Waypoint(position=(x, y, z + 0.15), orientation=q, gripper_open=False)]


def test_the_table_grasps_across_the_narrow_side_and_refuses_what_it_cannot_do():
    table = ScriptedTable()
    reset = table.reset(seed=3)
    assert {o.name for o in reset.objects} == SNACKS and sorted(reset.listed) == sorted(SNACKS)
    assert table.reset(seed=3).listed == reset.listed            # a function of the seed
    out = table.execute(_grasp(table, "chocolate"), "ep-t1")
    assert out.completed and out.grasped_object == out.holding == "chocolate" and out.lifted
    # the planner re-observes after each execute: the held object moved with the hand
    assert table.observe(["chocolate"]).objects[0].aabb_min[2] > 0.1
    table.reset(seed=3)
    along = table.execute(_grasp(table, "chocolate", math.pi / 2), "ep-t2")  # 10 cm > 8 cm
    assert along.completed and along.grasped_object is None and not along.lifted
    table.reset(seed=3)
    far = table.execute([Waypoint(position=(0.95, 0.0, 0.1))], "ep-t3")
    below = table.execute([Waypoint(position=(0.5, 0.0, -0.02))], "ep-t3")
    assert far.failure == below.failure == "unreachable" and not far.completed
    with pytest.raises(ServiceError) as bad:
        table.execute([Waypoint(position=(0.5, 0.0, 0.1), orientation=(0, 0, 0, 0))])
    assert bad.value.code == "invalid_waypoint"
    with pytest.raises(ServiceError) as unknown:
        table.observe(["cookie"])
    assert unknown.value.code == "unknown_object"
    with pytest.raises(ServiceError) as scene:
        table.reset(scene="../secrets")
    assert scene.value.code == "invalid_scene"


def test_the_planner_episode_runs_on_the_table_in_process():
    from services.planner.episode import EpisodeRunner
    from services.planner.lmps import LmpRuntime
    from tests.planner.planner_fakes import oracle_model

    table = ScriptedTable()
    for seed, prefer in [(1, "apple"), (2, "chocolate"), (3, "granola"), (4, "pasta")]:
        runner = EpisodeRunner(LmpRuntime(oracle_model(prefer)), table, lambda event: None)
        closed = runner.run(TaskRequested(source="test", user_id="t", scene_seed=seed,
                                          instruction="grab me a snack"), {}).closed
        assert closed.success and closed.grasped_object == prefer, (closed.failure_mode,
                                                                    closed.reason)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ask_end_to_end_on_the_table_robot(bus, service, data_dir, model_cache_dir, capsys):
    from steerposer.cli import main

    started = time.monotonic()
    # No vector is needed: a new user has no alpha, so nothing is steered, and llm_steer
    # does not train its built-in concepts on start.
    llm_env = {"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
               "STEERPOSER_LLM_TRAIN_ON_START": "false"}
    service("event_log", alive="event_log", bus=bus)
    llm = service("services.llm_steer", env=llm_env)          # loads while the rest start
    robot = service("examples.table_robot", alive="sim", bus=bus, timeout=60)
    service("services.planner", env={"STEERPOSER_PLANNER_RECORD": "false"},
            alive="planner", bus=bus, timeout=120)
    deadline = time.monotonic() + 300
    while not bus.is_alive("llm_steer", timeout=0.5):
        assert llm.alive and time.monotonic() < deadline, llm.output()[-3000:]
    # the token says "sim", but what answers is the table
    seen = bus.request(OBSERVE_KEY, ObserveRequest(names=["gripper", "apple"], max_points=0),
                       ObserveReply)
    assert seen.gripper.position == (0.30, 0.0, 0.45) and seen.objects[1].n_points > 0
    with pytest.raises(RequestFailed) as unknown:
        bus.request(OBSERVE_KEY, ObserveRequest(names=["cookie"]), ObserveReply)
    assert unknown.value.code == "unknown_object"
    capsys.readouterr()

    asked = time.monotonic()
    code = main(["ask", "--user", "table-tester", "grab me a snack", "--seed", "5", "--json",
                 "--timeout", "400"])
    printed = capsys.readouterr()
    assert code == 0, printed.err[-3000:]
    result = json.loads(printed.out)
    assert result["success"], (result, robot.output()[-3000:])
    assert result["object"] in SNACKS and result["object"] == result["chosen_object"]
    ask_seconds = time.monotonic() - asked

    episode = result["episode_id"]
    sql = ("select type, source, payload->>'$.grasped_object' obj, payload->>'$.success' ok "
           f"from events where episode_id = '{episode}' order by seq")
    rows: list[dict] = []
    for _ in range(50):  # the log acknowledges the planner's and robot's events in batches
        assert main(["query", sql, "--json"]) == 0
        rows = json.loads(capsys.readouterr().out)["rows"]
        if any(r["type"] == "episode_closed" for r in rows):
            break
        time.sleep(0.2)
    closed = [r for r in rows if r["type"] == "episode_closed"]
    assert len(closed) == 1 and closed[0]["obj"] == result["object"], rows
    assert closed[0]["ok"] == "true" and closed[0]["source"] == "planner"
    outcomes = [r for r in rows if r["type"] == "outcome_recorded"]
    assert outcomes and all(r["source"] == "table_robot" for r in outcomes), rows
    assert outcomes[-1]["obj"] == result["object"]
    print(f"table robot end to end: grasped {result['object']}, "
          f"{time.monotonic() - started:.1f} s (ask {ask_seconds:.1f} s, "
          f"episode {result['seconds']} s)")
