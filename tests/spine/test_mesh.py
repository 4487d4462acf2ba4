"""Two Zenoh routers joined as a mesh (issue 17, item 3), on loopback.

Router B (the fixture's) carries the event log; router A joins it through a TCP proxy
(tests/helpers/tcp_proxy.py) that the test cuts and restores: the link between two
machines going down and coming back. Every process is a client of its nearest router.
"""
from __future__ import annotations

import subprocess
import sys
import time
from datetime import UTC, datetime

import pytest

from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from spine.bus import Bus, open_router
from spine.settings import CommonSettings
from tests.conftest import REPO, free_port
from tests.helpers.tcp_proxy import TcpProxy
from tests.helpers.waiting import wait_for

PRODUCER = str(REPO / "tests" / "helpers" / "producer.py")


@pytest.fixture
def router_a(zenoh_router):
    """Router A on its own free port, joined to the fixture's router (B) through a
    proxy: ``(endpoint of A, proxy)``."""
    proxy = TcpProxy(int(zenoh_router.rsplit(":", 1)[1])).start()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(CommonSettings(zenoh_router=endpoint), peers=[proxy.endpoint])
    yield endpoint, proxy
    session.close()
    proxy.close()


def sql(bus, q):
    return bus.request(QUERY_KEY, QueryRequest(sql=q, max_rows=100_000), QueryReply,
                       timeout=30).rows



def published_between(bus, source, start, end):
    """Stored events of ``source`` created (ts) in [start, end): published meanwhile."""
    return sql(bus, f"select count(*) from events where source = '{source}' and "
                    f"ts >= '{start.isoformat()}' and ts < '{end.isoformat()}'")[0][0]


def acked_ids(path):
    return path.read_text().split() if path.exists() else []


def test_router_peers_setting_takes_a_list_or_commas(monkeypatch):
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER_PEERS", "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447")
    assert CommonSettings().zenoh_router_peers == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER_PEERS", '["tcp/h:1"]')
    assert CommonSettings().zenoh_router_peers == ["tcp/h:1"]
    monkeypatch.delenv("STEERPOSER_ZENOH_ROUTER_PEERS")
    assert CommonSettings().zenoh_router_peers == []
    # the listen endpoints the same way: one endpoint given plainly was a traceback
    monkeypatch.setenv("STEERPOSER_ZENOH_LISTEN", "tcp/127.0.0.1:7611")
    assert CommonSettings().zenoh_listen == ["tcp/127.0.0.1:7611"]
    monkeypatch.setenv("STEERPOSER_ZENOH_LISTEN", '["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]')
    assert CommonSettings().zenoh_listen == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    monkeypatch.delenv("STEERPOSER_ZENOH_LISTEN")
    assert CommonSettings().zenoh_listen == ["tcp/127.0.0.1:0"]


def test_a_router_process_joins_another_and_a_bad_peer_is_refused(zenoh_router, tmp_path):
    """`python -m spine.router --connect` forwards between its clients and the other
    router's; a peer endpoint that is no endpoint fails at start, with a message."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "spine.router", "--listen", endpoint,
                             "--connect", zenoh_router], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert "joining routers" in proc.stdout.readline()
        here = Bus.open("here", CommonSettings(zenoh_router=zenoh_router), durable=False)
        there = Bus.open("there", CommonSettings(zenoh_router=endpoint), durable=False)
        try:
            here.declare_alive("mesh-probe")
            assert there.wait_alive("mesh-probe", timeout=10)
        finally:
            here.close()
            there.close()
    finally:
        proc.terminate()
        proc.wait(30)
    bad = subprocess.run([sys.executable, "-m", "spine.router", "--listen",
                          f"tcp/127.0.0.1:{free_port()}", "--connect", "nonsense"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "router: cannot" in bad.stderr, bad.stderr


def test_cutting_the_link_between_routers_loses_no_acknowledged_event(
        bus, service, router_a, tmp_path, data_dir):
    """A producer behind router A publishes while the event log sits behind router B;
    the link between the routers is cut mid-stream and restored. Every event the
    producer saw acknowledged is stored once, and all of them arrive."""
    endpoint_a, proxy = router_a
    service("event_log", alive="event_log", bus=bus,
            env={"STEERPOSER_LOG_ROLL_SECONDS": "0.5"})
    n = 2000
    acked = tmp_path / "acked.txt"
    producer = subprocess.Popen(
        [sys.executable, PRODUCER, "far", str(n), str(acked), "--every", "0.001"],
        cwd=REPO, env={**__import__("os").environ, "STEERPOSER_ZENOH_ROUTER": endpoint_a})
    try:
        assert wait_for(lambda: len(acked_ids(acked)) >= 300, timeout=60), \
            "nothing crossed the mesh before the cut"
        proxy.cut()
        cut_at = datetime.now(UTC)
        time.sleep(0.3)   # acks already past the proxy may still be written
        at_cut = len(acked_ids(acked))
        time.sleep(2.0)   # down for longer than a retry: the producer must re-send
        assert len(acked_ids(acked)) == at_cut, "acknowledgements crossed a cut link"
        restored_at = datetime.now(UTC)
        proxy.restore()
        assert producer.wait(120) == 0, "the producer's outbox never drained"
    finally:
        if producer.poll() is None:
            producer.kill()
    ids = acked_ids(acked)
    assert at_cut < n, "the cut came after the stream had ended: it proves nothing"
    assert proxy.connections >= 2, "router A never re-connected"
    rows = sql(bus, "select event_id, count(*) from events where source = 'far' group by 1")
    stored = {r[0]: r[1] for r in rows}
    assert set(ids) <= set(stored), "an acknowledged event is missing"
    assert all(c == 1 for c in stored.values()), "an event stored twice"
    assert len(stored) == n
    assert published_between(bus, "far", cut_at, restored_at) > 0, \
        "no event was published while the link was down"


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_an_episode_across_two_routers_survives_a_cut_link(
        bus, service, router_a, tmp_path, data_dir, steer_engine, model_cache_dir):
    """The robot (planner + sim) behind router A; llm_steer, the calibrator and the event
    log behind router B. The link is cut while an episode runs and restored: the episode
    closes (failed, with its reason, if a model call was cut off), every event the
    producers had acknowledged is in the log exactly once, and the next episode across
    the restored link succeeds."""
    import os
    import shutil

    from schemas.events import EpisodeClosed, TaskRequested

    endpoint_a, proxy = router_a
    at_a = {"STEERPOSER_ZENOH_ROUTER": endpoint_a}
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    service("event_log", alive="event_log", bus=bus)
    service("services.llm_steer", alive="llm_steer", bus=bus, timeout=900,
            env={"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
                 "STEERPOSER_LLM_TRAIN_ON_START": "false"})
    service("services.calibrator", alive="calibrator", bus=bus, timeout=300)
    # the bus of the test is B's: these come alive there only through the mesh
    service("services.sim", alive="sim", bus=bus, timeout=120,
            env={**at_a, "STEERPOSER_SIM_RECORD": "false"})
    service("services.planner", alive="planner", bus=bus, timeout=120,
            env={**at_a, "STEERPOSER_PLANNER_RECORD": "false"})

    acked_file = tmp_path / "acked.txt"
    producer = subprocess.Popen(   # a stream behind A that nobody acts on, 20 a second
        [sys.executable, PRODUCER, "stream", "100000", str(acked_file), "--kind", "error",
         "--every", "0.05"], cwd=REPO, env={**os.environ, **at_a})
    driver = Bus.open("driver", CommonSettings(zenoh_router=endpoint_a),
                      retry_base=0.3, retry_cap=1.0)
    driver_acked: list[str] = []
    driver.on_ack = driver_acked.extend

    def closed(episode_id, timeout):
        def get():
            try:
                rows = sql(bus, "select payload from events where type = 'episode_closed' "
                                f"and episode_id = '{episode_id}'")
            except Exception:
                return None
            return EpisodeClosed.model_validate_json(rows[0][0]) if rows else None
        deadline = time.monotonic() + timeout
        while (c := get()) is None and time.monotonic() < deadline:
            time.sleep(0.5)
        return c

    try:
        first = TaskRequested(source="driver", user_id="mesh-user",
                              instruction="grab me a snack", scene_seed=0)
        driver.publish(first)
        assert wait_for(lambda: sql(bus, "select count(*) from events where episode_id = "
                                         f"'{first.episode_id}' and type = "
                                         "'lmp_code_generated'")[0][0] > 0, timeout=900), \
            "the planner never got an LMP call across the mesh"
        proxy.cut()   # mid-episode: the planner is waiting on llm_steer, over there
        cut_at = datetime.now(UTC)
        time.sleep(3.0)
        restored_at = datetime.now(UTC)
        proxy.restore()
        one = closed(first.episode_id, timeout=900)
        assert one is not None, "the episode running at the cut never closed"
        # routes to the other side settle a moment after the link is back: an ask before
        # that fails at once ("nobody serves steerposer/llm/choose_batch"), as any call to
        # a service not there yet does; the planner is a client of A, as the driver is
        assert driver._matching("steerposer/llm/choose_batch", grace=60), \
            "llm_steer never became reachable from A again"

        second = TaskRequested(source="driver", user_id="mesh-user",
                               instruction="grab me a snack", scene_seed=0)
        driver.publish(second)
        two = closed(second.episode_id, timeout=900)
        assert two is not None and two.success, two
        assert driver.flush(60)
        producer.terminate()   # what it had acknowledged is in its file
        producer.wait(30)
    finally:
        driver.close()
        if producer.poll() is None:
            producer.kill()

    assert proxy.connections >= 2, "router A never re-connected"
    acked = set(acked_file.read_text().split()) | set(driver_acked)
    stored = dict(sql(bus, "select event_id, count(*) from events group by 1"))
    assert acked <= set(stored), "an acknowledged event is missing"
    assert all(c == 1 for c in stored.values()), "an event stored twice"
    assert {first.event_id, second.event_id} <= acked
    assert published_between(bus, "stream", cut_at, restored_at) > 0, \
        "no event published while the link was down reached the log"
    per_episode = dict(sql(bus, "select episode_id, count(*) filter (where type = "
                                "'episode_closed') from events where episode_id in "
                                f"('{first.episode_id}', '{second.episode_id}') group by 1"))
    assert per_episode == {first.episode_id: 1, second.episode_id: 1}
    print(f"\nMESH first episode: success={one.success} failure_mode={one.failure_mode} "
          f"reason={one.reason!r}; second: {two.chosen_object}, "
          f"{len(acked)} acknowledged events, {proxy.connections} connections")


def test_a_request_cut_off_by_the_link_is_sent_again_when_asked_to(zenoh_router, router_a):
    """A request in flight when the link between the routers dies gets no reply: without
    ``retry_lost`` it raises Unavailable at once; with it, it is sent again once the
    server is reachable and returns the answer (the server ran it twice)."""
    from pydantic import BaseModel

    from spine.errors import Unavailable

    class Ping(BaseModel):
        n: int

    endpoint_a, proxy = router_a
    calls: list[int] = []

    finished: dict[int, float] = {}

    def slow(p: Ping) -> Ping:
        calls.append(p.n)
        time.sleep(1.0)
        finished.setdefault(p.n, time.monotonic())
        return p

    server = Bus.open("far-server", CommonSettings(zenoh_router=zenoh_router), durable=False)
    client = Bus.open("near-client", CommonSettings(zenoh_router=endpoint_a), durable=False)
    try:
        server.serve("test/slow", Ping, slow, workers=4)
        assert client._matching("test/slow", grace=10), "the route never came up"

        def cut_while_in_flight():
            time.sleep(0.3)
            proxy.cut()
            time.sleep(0.7)
            proxy.restore()

        import threading
        cutter = threading.Thread(target=cut_while_in_flight)
        cutter.start()
        with pytest.raises(Unavailable):
            client.request("test/slow", Ping(n=1), Ping, timeout=10)
        failed_at = time.monotonic()
        cutter.join()
        assert wait_for(lambda: 1 in finished, timeout=10)
        assert failed_at < finished[1], "should fail at the cut, not wait for the answer"
        assert client._matching("test/slow", grace=15), "the route never came back"

        cutter = threading.Thread(target=cut_while_in_flight)
        cutter.start()
        assert client.request("test/slow", Ping(n=2), Ping, timeout=10, retry_lost=30).n == 2
        cutter.join()
        assert calls.count(2) == 2, calls
    finally:
        client.close()
        server.close()
