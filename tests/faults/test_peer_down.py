"""A service whose peer is down answers "unavailable" at once, not after a hang; a hung
peer makes the CLI time out with a message (issue 8, item 1).

Real processes on a real router: event_log and the calibrator, with llm_steer absent;
SIGSTOP stands in for a service that is alive on the bus but never answers.
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas.calibrator import KEY_VALIDATE, ValidateReply, ValidateRequest
from schemas.events import ProjectionsComputed, RatingSubmitted, SteeringVectorTrained
from spine.errors import RequestFailed, Unavailable
from tests.conftest import free_port
from tests.faults.liveliness import wait_gone

STEERPOSER = str(Path(sys.executable).parent / "steerposer")


def cli(*args, env=None, timeout=60):
    t = time.monotonic()
    r = subprocess.run([STEERPOSER, *args], capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, **(env or {})})
    return r, time.monotonic() - t


def seed_a_user(bus, user="pat", n=6):
    """What the calibrator needs to know a user and a concept without llm_steer."""
    bus.publish(SteeringVectorTrained(source="llm_steer", concept="healthiness",
                                      vector_id="vec-1", path="x", method="pca", model_id="m",
                                      num_layers=30, hidden_size=576, token_position="last",
                                      dataset_hash="h", n_pairs=10))
    for i in range(n):
        liked = i % 2 == 0
        r = RatingSubmitted(source="test", user_id=user, score=1 if liked else -1,
                            origin="import", query=f"snack {i // 2}?",
                            continuation="an apple" if liked else "a chocolate bar")
        bus.publish(r)
        bus.publish(ProjectionsComputed(
            source="calibrator", user_id=user, rating_event_id=r.event_id,
            concept="healthiness", vector_id="vec-1", layer_ids=list(range(30)),
            first=[(1.0 if liked else -1.0) + 0.01 * i] * 30))
    assert bus.flush(20)


def test_peer_down_is_unavailable_at_once_and_a_hung_peer_times_out(bus, service):
    service("event_log", alive="event_log", bus=bus)
    seed_a_user(bus)
    calib = service("services.calibrator", alive="calibrator", bus=bus,
                    env={"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0"})

    # the calibrator's peer (llm_steer) is down: a clear error, fast
    t = time.monotonic()
    with pytest.raises(RequestFailed) as e:
        bus.request(KEY_VALIDATE, ValidateRequest(user_id="pat"), ValidateReply, timeout=30)
    assert e.value.code == "llm_unavailable" and "nobody serves" in e.value.message
    assert time.monotonic() - t < 5

    # the CLI: a service that is down is named, fast
    r, took = cli("sim", "reset", "--seed", "1")
    assert r.returncode == 1 and "sim is not running" in r.stderr and took < 10, (r.stderr, took)

    # a hung calibrator (alive on the bus, never answering): the CLI times out and says so
    os.kill(calib.proc.pid, signal.SIGSTOP)
    try:
        r, took = cli("alpha", "--user", "pat", env={"STEERPOSER_REQUEST_TIMEOUT": "2"})
    finally:
        os.kill(calib.proc.pid, signal.SIGCONT)
    assert r.returncode == 1 and "timed out" in r.stderr, r.stderr
    assert took < 15 and "Traceback" not in r.stderr

    # and once it runs again it answers
    r, _ = cli("alpha", "--user", "pat", "--json")
    assert r.returncode == 0, r.stderr

    # the calibrator gone for good: the CLI reads the last alpha from the log instead
    calib.kill9()
    wait_gone(bus, "calibrator")
    r, _ = cli("alpha", "--user", "pat", "--json")
    assert r.returncode == 0 and "alpha" in r.stdout, r.stderr
    with pytest.raises(Unavailable):
        bus.request(KEY_VALIDATE, ValidateRequest(user_id="pat"), ValidateReply, timeout=5,
                    grace=0.5)


def test_cli_without_a_router_says_so_instead_of_hanging(data_dir):
    r, took = cli("status", env={"STEERPOSER_ZENOH_ROUTER": f"tcp/127.0.0.1:{free_port()}",
                                 "STEERPOSER_CLI_CONNECT_TIMEOUT": "1"})
    assert r.returncode == 1 and "cannot reach the Zenoh router" in r.stderr
    assert took < 10 and "Traceback" not in r.stderr


def test_a_process_that_forgets_to_close_its_bus_still_exits(zenoh_router):
    """zenoh-python runs Python callbacks on non-daemon threads that live as long as the
    session: a forgotten open Bus used to hang the process at exit for ever."""
    code = ("from spine.bus import Bus\n"
            "from schemas.log import StatusRequest\n"
            "bus = Bus.open('forgetful')\n"                      # durable: an ack subscriber
            "bus.subscribe(None, print)\n"
            "bus.serve('test/forgetful', StatusRequest, lambda r: r)\n"
            "print('exiting without close', flush=True)\n")
    t = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60, env=os.environ.copy(), cwd=Path(__file__).parents[2])
    assert r.returncode == 0 and "exiting without close" in r.stdout, r.stderr
    assert time.monotonic() - t < 20
