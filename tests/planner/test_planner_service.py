"""The planner on the real bus with the real sim; the model is scripted (no weights).

llm_steer's keys are served by this test with the oracle coder, so what is tested is the
planner's wiring: TaskRequested in, LmpCodeGenerated / TrajectoryPlanned / EpisodeClosed
out, alpha from AlphaUpdated or the override, the Rerun recording, and `steerposer ask`.
"""
import json
import queue
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas.events import (
    AlphaUpdated,
    EpisodeClosed,
    LmpCodeGenerated,
    TaskRequested,
    TrajectoryPlanned,
)
from schemas.llm import (
    KEY_CHOOSE,
    KEY_CHOOSE_BATCH,
    KEY_GENERATE,
    ChooseBatchRequest,
    ChooseRequest,
    GenerateRequest,
)
from tests.planner.planner_fakes import oracle_model


@pytest.fixture
def world(data_dir):
    from services.sim.recording import Recordings
    from services.sim.world import SimWorld
    w = SimWorld(recordings=Recordings(data_dir))
    yield w
    w.close()


@pytest.fixture
def fake_llm_and_sim(bus, world):
    """llm_steer's keys answered by the oracle (prefers apple), and the real sim."""
    from services.sim.service import SimService

    oracle = oracle_model(prefer="apple")
    bus.serve(KEY_GENERATE, GenerateRequest, oracle.generate)
    bus.serve(KEY_CHOOSE, ChooseRequest, oracle.choose)
    bus.serve(KEY_CHOOSE_BATCH, ChooseBatchRequest, oracle.choose_batch)
    SimService(bus, world).register()
    return oracle


def collect(bus, types):
    got: queue.Queue = queue.Queue()
    bus.subscribe(types, got.put)
    return got


def wait_for(got: queue.Queue, episode_id: str, kind, timeout=60.0):
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        try:
            event = got.get(timeout=0.5)
        except queue.Empty:
            continue
        if getattr(event, "episode_id", None) == episode_id:
            seen.append(event)
            if isinstance(event, kind):
                return event, seen
    raise TimeoutError(f"no {kind.__name__} for {episode_id}; saw {[e.type for e in seen]}")


def test_task_becomes_an_episode_with_events_and_a_recording(bus, fake_llm_and_sim, data_dir):
    from services.planner.service import PlannerService
    from services.planner.settings import PlannerSettings

    got = collect(bus, [LmpCodeGenerated, TrajectoryPlanned, EpisodeClosed])
    planner_bus = type(bus).open("planner")
    service = PlannerService(planner_bus, PlannerSettings())
    service.start()
    try:
        # the user's alpha arrives as an event; the decision LMP must be steered with it
        bus.publish(AlphaUpdated(source="calibrator", user_id="sammy", concept="healthiness",
                                 alpha=1.25, n_ratings=4))
        # an eco alpha too: the snacks carry no eco attribute, so it must not steer here
        bus.publish(AlphaUpdated(source="calibrator", user_id="sammy", concept="eco",
                                 alpha=-1.5, n_ratings=4))
        deadline = time.monotonic() + 10
        while service.alphas.alpha("sammy") != {"healthiness": 1.25, "eco": -1.5}:
            assert time.monotonic() < deadline, "AlphaUpdated never reached the planner"
            time.sleep(0.05)
        task = TaskRequested(source="cli", user_id="sammy", instruction="grab me a snack",
                             scene_seed=3)
        bus.publish(task)
        bus.publish(task)            # a redelivered task runs once
        closed, seen = wait_for(got, task.episode_id, EpisodeClosed)
    finally:
        service.stop()
        planner_bus.close()
    assert closed.success, closed.reason
    assert closed.chosen_object == closed.grasped_object == "apple"
    assert closed.alpha == {"healthiness": 1.25}
    code_events = [e for e in seen if isinstance(e, LmpCodeGenerated)]
    lmps = [e.lmp for e in code_events]
    assert lmps[:3] == ["decision", "planner", "composer"]
    assert {"get_affordance_map", "get_gripper_map"} <= set(lmps)
    assert all(e.ran and e.error is None for e in code_events)
    decision = code_events[0]
    assert decision.steering == {"healthiness": 1.25} and decision.code == "apple"
    assert all(e.steering == {} for e in code_events[1:])       # code LMPs unsteered
    plans = [e for e in seen if isinstance(e, TrajectoryPlanned)]
    assert len(plans) == 2 and plans[0].target_object == "apple"
    assert not plans[0].waypoints[-1].gripper_open and not plans[1].waypoints[-1].gripper_open
    assert closed.recording and closed.recording.endswith(f"{task.episode_id}.planner.rrd")
    assert (data_dir / "recordings" / f"{task.episode_id}.planner.rrd").stat().st_size > 0
    assert sum(1 for e in seen if isinstance(e, EpisodeClosed)) == 1


def test_steerposer_ask_runs_one_episode_with_an_alpha_override(bus, fake_llm_and_sim, service,
                                                                 data_dir):
    service("services.planner", alive="planner", bus=bus, timeout=60)
    out = subprocess.run([sys.executable, "-m", "steerposer.cli", "ask", "--user", "aakash",
                          "grab me a snack", "--alpha", "healthiness=-1.5", "--seed", "1",
                          "--json", "--timeout", "120"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["success"] is True and result["object"] == "apple"
    assert result["alpha"] == {"healthiness": -1.5}
    assert result["episode_id"].startswith("ep-")
    # both recordings are complete when ask returns, and one command opens them together
    episode = result["episode_id"]
    files = result["recordings"]
    assert [Path(f).name for f in files] == [f"{episode}.planner.rrd", f"{episode}.sim.rrd"]
    assert result["recording"] == files[0] and result["view"] == shlex.join(["rerun", *files])
    for f in files:
        verify = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify",
                                 f], capture_output=True, text=True, timeout=60)
        assert verify.returncode == 0, (f, verify.stderr[-2000:])


def test_ask_refuses_bad_arguments_with_exit_code_2(zenoh_router):
    out = subprocess.run([sys.executable, "-m", "steerposer.cli", "ask", "--user", "bad/name",
                          "grab me a snack"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "user_id" in out.stderr
    out = subprocess.run([sys.executable, "-m", "steerposer.cli", "ask", "--user", "sam",
                          "grab me a snack", "--alpha", "healthiness"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "CONCEPT=VALUE" in out.stderr
