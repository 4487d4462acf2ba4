"""A planner stopped in the middle of an episode still closes it, durably (issue 13).

Real router, real event_log and planner processes; llm_steer's keys are served by this
test with the oracle coder, whose code generation hangs until released, so SIGINT reaches
the planner while its episode waits for the model; the sim is a real PyBullet world in
this process, recording. The episode must end as ``interrupted``, its EpisodeClosed be
in the log before the planner exits, both Rerun files be complete, and the planner leave
quietly.
"""
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from schemas.events import TaskRequested
from schemas.llm import (
    KEY_CHOOSE,
    KEY_CHOOSE_BATCH,
    KEY_GENERATE,
    ChooseBatchRequest,
    ChooseRequest,
    GenerateRequest,
)
from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from tests.planner.planner_fakes import oracle_model

pytestmark = pytest.mark.timeout(180)
RERUN = str(Path(sys.executable).with_name("rerun"))


@pytest.fixture
def hanging_llm_and_sim(bus, data_dir):
    """The oracle for choose; generate blocks until ``release`` (``generating`` is set
    when a call has arrived); the real sim with recordings under data_dir."""
    from services.sim.recording import Recordings
    from services.sim.service import SimService
    from services.sim.world import SimWorld

    oracle = oracle_model(prefer="apple")
    generating, release = threading.Event(), threading.Event()

    def generate(request):
        generating.set()
        release.wait(60)
        return oracle.generate(request)

    bus.serve(KEY_GENERATE, GenerateRequest, generate)
    bus.serve(KEY_CHOOSE, ChooseRequest, oracle.choose)
    bus.serve(KEY_CHOOSE_BATCH, ChooseBatchRequest, oracle.choose_batch)
    world = SimWorld(recordings=Recordings(data_dir))
    SimService(bus, world).register()
    yield generating, release
    release.set()
    world.close()


def test_sigint_during_an_episode_closes_it_in_the_log_and_exits_cleanly(
        bus, service, data_dir, hanging_llm_and_sim):
    generating, release = hanging_llm_and_sim
    service("event_log", alive="event_log", bus=bus)
    planner = service("services.planner", alive="planner", bus=bus, timeout=60)
    task = TaskRequested(source="cli", user_id="sammy", instruction="grab me a snack",
                         scene_seed=3)
    bus.publish(task)
    assert generating.wait(60), "the planner never asked for code"

    planner.proc.send_signal(signal.SIGINT)
    started = time.monotonic()
    code = planner.proc.wait(30)
    stopped_in = time.monotonic() - started
    release.set()
    assert code == 0, planner.output()[-3000:]
    assert stopped_in < 10, stopped_in          # the model call was cancelled, not awaited

    # in the log when the planner was gone: it flushed before closing its bus
    rows = bus.request(QUERY_KEY, QueryRequest(sql=(
        "select payload->>'$.success', payload->>'$.failure_mode', payload->>'$.reason', "
        "payload->'$.recordings' from events where type = 'episode_closed' "
        f"and episode_id = '{task.episode_id}'")), QueryReply, timeout=30).rows
    assert len(rows) == 1, rows
    success, mode, reason, recordings = rows[0]
    assert (success, mode, reason) == ("false", "interrupted", "the planner is stopping")
    files = sorted(json.loads(recordings))
    assert [Path(f).name for f in files] == [f"{task.episode_id}.planner.rrd",
                                             f"{task.episode_id}.sim.rrd"]
    for f in files:   # both finished although the episode was cut short
        verify = subprocess.run([RERUN, "rrd", "verify", f], capture_output=True, text=True,
                                timeout=60)
        assert verify.returncode == 0, (f, verify.stderr[-2000:])

    out = planner.output()
    assert "interrupted" in out
    assert "terminate called" not in out and "Traceback" not in out, out[-3000:]


def test_a_stop_lets_an_episode_that_is_finishing_keep_its_recordings(
        bus, hanging_llm_and_sim, monkeypatch):
    """On a loaded machine finishing the Rerun files can outlast ``stop_seconds``; the stop
    must then wait for the episode's own close, not publish a bare one without them."""
    from schemas.events import EpisodeClosed
    from services.planner.service import PlannerService
    from services.planner.settings import PlannerSettings
    from services.sim.world import SimWorld

    generating, _release = hanging_llm_and_sim
    finish = SimWorld.close_episode

    def slow_close_episode(world, episode):
        time.sleep(1.5)           # three times stop_seconds
        return finish(world, episode)

    monkeypatch.setattr(SimWorld, "close_episode", slow_close_episode)
    closed: list[EpisodeClosed] = []
    bus.subscribe([EpisodeClosed], closed.append)
    planner_bus = type(bus).open("planner")
    service = PlannerService(planner_bus, PlannerSettings(stop_seconds=0.5))
    service.start()
    try:
        task = TaskRequested(source="cli", user_id="sammy", instruction="grab me a snack",
                             scene_seed=3)
        bus.publish(task)
        assert generating.wait(60), "the planner never asked for code"
        service.stop()
        deadline = time.monotonic() + 10
        while not closed and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        planner_bus.close()
    assert len(closed) == 1, closed
    assert closed[0].failure_mode == "interrupted"
    assert sorted(Path(f).name for f in closed[0].recordings) == [
        f"{task.episode_id}.planner.rrd", f"{task.episode_id}.sim.rrd"]


def test_a_planner_that_died_mid_episode_has_it_closed_by_the_next_one(
        bus, service, hanging_llm_and_sim):
    """SIGKILL leaves a TaskRequested with no EpisodeClosed; the robot's next planner
    closes it at start as interrupted (not run), and leaves other robots' episodes alone."""
    from services.planner.service import ORPHAN_REASON

    generating, release = hanging_llm_and_sim
    service("event_log", alive="event_log", bus=bus)
    planner = service("services.planner", alive="planner", bus=bus, timeout=60)
    task = TaskRequested(source="cli", user_id="sammy", instruction="grab me a snack",
                         scene_seed=3)
    other_robot = TaskRequested(source="cli", user_id="sammy", robot_id="r2",
                                instruction="grab me a snack")
    bus.publish(task)
    bus.publish(other_robot)
    assert bus.flush(10)
    assert generating.wait(60), "the planner never asked for code"
    planner.proc.kill()
    planner.proc.wait(10)
    release.set()

    def closes() -> dict[str, tuple]:
        rows = bus.request(QUERY_KEY, QueryRequest(sql=(
            "select episode_id, payload->>'$.failure_mode', payload->>'$.reason' "
            "from events where type = 'episode_closed'")), QueryReply, timeout=30).rows
        return {r[0]: tuple(r[1:]) for r in rows}

    assert closes() == {}, "a killed planner closed its episode"
    again = service("services.planner", alive="planner", bus=bus, timeout=60)
    deadline = time.monotonic() + 20
    while not closes() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert closes() == {task.episode_id: ("interrupted", ORPHAN_REASON)}
    assert "closed 1 episode(s) of robot r1" in again.output()
