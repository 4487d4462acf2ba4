"""The sim as a real process behind a real Zenoh router on 127.0.0.1."""
from __future__ import annotations

import queue
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.events import OutcomeRecorded, Waypoint
from schemas.grasping import top_down_grasp
from schemas.sim import (
    CLOSE_EPISODE_KEY,
    EXECUTE_KEY,
    OBSERVE_KEY,
    RESET_KEY,
    CloseEpisodeReply,
    CloseEpisodeRequest,
    ExecuteReply,
    ExecuteRequest,
    ObserveReply,
    ObserveRequest,
    ResetReply,
    ResetRequest,
)
from services.sim.recording import recording_path
from services.sim.scene import listing_order, load_scene
from spine.errors import RequestFailed

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def sim(service, bus):
    return service("services.sim", alive="sim", bus=bus)


def test_reset_observe_execute_over_the_bus_publish_an_outcome(sim, bus, data_dir):
    outcomes: queue.Queue = queue.Queue()
    bus.subscribe([OutcomeRecorded], outcomes.put)

    scene = bus.request(RESET_KEY, ResetRequest(seed=4, episode_id="ep-bus1"), ResetReply)
    # listed in the seed's shuffled order, the same as in this process
    assert scene.scene == "snacks" and scene.listed == listing_order(load_scene("snacks"), 4)
    assert sorted(o.name for o in scene.objects) == ["apple", "chocolate", "granola", "pasta"]
    assert scene.workspace.voxels == (100, 100, 100)

    seen = bus.request(OBSERVE_KEY, ObserveRequest(names=["granola", "gripper", "table"],
                                                   max_points=64), ObserveReply)
    granola = seen.objects[0]
    assert granola.name == "granola" and 0 < len(granola.points) <= 64 and granola.occupancy

    reply = bus.request(EXECUTE_KEY, ExecuteRequest(episode_id="ep-bus1", user_id="ann",
                                                    waypoints=top_down_grasp(granola)),
                        ExecuteReply, timeout=60)
    assert reply.completed and reply.grasped_object == "granola" and reply.lifted

    event = outcomes.get(timeout=10)
    assert isinstance(event, OutcomeRecorded) and event.event_id == reply.outcome_event_id
    assert (event.episode_id, event.user_id, event.source) == ("ep-bus1", "ann", "sim")
    assert event.completed and event.grasped_object == "granola" and event.lifted

    # the recording is finished when the episode is closed (the planner's call before its
    # EpisodeClosed), not only when the next episode starts: rerun verifies it at once
    path = recording_path(data_dir, "ep-bus1")
    assert rerun_verify(path).returncode != 0       # still open: no footer yet
    closed = bus.request(CLOSE_EPISODE_KEY, CloseEpisodeRequest(episode_id="ep-bus1"),
                         CloseEpisodeReply)
    assert closed.recording == str(path) and path.stat().st_size > 10_000
    verify = rerun_verify(path)
    assert verify.returncode == 0, verify.stderr[-2000:]
    # a late call for the closed episode does not reopen (and overwrite) its file
    size = path.stat().st_size
    bus.request(OBSERVE_KEY, ObserveRequest(names=["apple"], episode_id="ep-bus1"), ObserveReply)
    assert path.stat().st_size == size and rerun_verify(path).returncode == 0
    # an episode the sim never saw has no recording
    assert bus.request(CLOSE_EPISODE_KEY, CloseEpisodeRequest(episode_id="ep-never"),
                       CloseEpisodeReply).recording is None


def rerun_verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify",
                           str(path)], capture_output=True, text=True, timeout=60)


def test_bad_requests_get_clean_errors_and_the_service_keeps_serving(sim, bus):
    bus.request(RESET_KEY, ResetRequest(seed=1), ResetReply)
    with pytest.raises(RequestFailed) as err:
        bus.request(OBSERVE_KEY, ObserveRequest(names=["banana"]), ObserveReply)
    assert err.value.code == "unknown_object" and "apple" in err.value.message

    with pytest.raises(RequestFailed) as err:
        bus.request(RESET_KEY, ResetRequest(scene="moon"), ResetReply)
    assert err.value.code == "invalid_scene" and "snacks" in err.value.message
    with pytest.raises(RequestFailed) as err:   # no reading the service's files
        bus.request(RESET_KEY, ResetRequest(scene="/etc/passwd"), ResetReply)
    assert err.value.code == "invalid_scene" and "not a path" in err.value.message

    # NaN cannot travel as JSON: it arrives as null and the request is malformed
    nan = ExecuteRequest(episode_id="ep-bad", waypoints=[Waypoint(position=(0.5, float("nan"), 0.2))])
    with pytest.raises(RequestFailed) as err:
        bus.request(EXECUTE_KEY, nan, ExecuteReply)
    assert err.value.code == "bad_request" and "position" in err.value.message

    far = ExecuteRequest(episode_id="ep-bad", waypoints=[Waypoint(position=(2.0, 0.0, 0.2))])
    reply = bus.request(EXECUTE_KEY, far, ExecuteReply)
    assert not reply.completed and reply.failure == "unreachable"

    seen = bus.request(OBSERVE_KEY, ObserveRequest(names=["apple"]), ObserveReply)
    reply = bus.request(EXECUTE_KEY, ExecuteRequest(episode_id="ep-bad",
                                                    waypoints=top_down_grasp(seen.objects[0])),
                        ExecuteReply, timeout=60)
    assert reply.completed and reply.grasped_object == "apple"
    assert sim.alive


def _listening_addresses(port: int) -> set[str]:
    """IPv4/IPv6 addresses with a TCP socket listening on ``port`` (from /proc/net/tcp*)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            address, hex_port = local.rsplit(":", 1)
            if state == "0A" and int(hex_port, 16) == port:   # 0A = LISTEN
                found.add(address)
    return found


def test_serve_hosts_a_loopback_web_viewer_that_stops_with_the_service(service, bus):
    import time
    import urllib.request

    from tests.conftest import free_port

    port = free_port()
    sim = service("services.sim", alive="sim", bus=bus,
                  env={"STEERPOSER_SIM_SERVE": "true", "STEERPOSER_SIM_WEB_PORT": str(port)})
    bus.request(RESET_KEY, ResetRequest(seed=1, episode_id="ep-served"), ResetReply)
    deadline = time.monotonic() + 20
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as page:
                assert page.status == 200
                break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)
    # only on loopback: 0100007F is 127.0.0.1 in /proc's little-endian hex
    assert _listening_addresses(port) == {"0100007F"}
    assert sim.stop() == 0
    time.sleep(0.5)
    assert _listening_addresses(port) == set()   # the viewer went with the service
