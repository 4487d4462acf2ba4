"""Two Zenoh routers joined as a mesh (issue 17, item 3), on loopback.

Router B (the fixture's) carries the event log; router A joins it through a TCP proxy
(tests/helpers/tcp_proxy.py) that the test cuts and restores: the link between two
machines going down and coming back. Every process is a client of its nearest router.
"""
from __future__ import annotations

import subprocess
import sys
import time

import pytest

from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from spine.bus import Bus, open_router
from spine.settings import CommonSettings
from tests.conftest import REPO, free_port
from tests.helpers.tcp_proxy import TcpProxy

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


def wait_for(pred, timeout=30.0, step=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False


def acked_ids(path):
    return path.read_text().split() if path.exists() else []


def test_router_peers_setting_takes_a_list_or_commas(monkeypatch):
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER_PEERS", "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447")
    assert CommonSettings().zenoh_router_peers == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER_PEERS", '["tcp/h:1"]')
    assert CommonSettings().zenoh_router_peers == ["tcp/h:1"]
    monkeypatch.delenv("STEERPOSER_ZENOH_ROUTER_PEERS")
    assert CommonSettings().zenoh_router_peers == []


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
    n = 3000
    acked = tmp_path / "acked.txt"
    producer = subprocess.Popen(
        [sys.executable, PRODUCER, "far", str(n), str(acked), "--every", "0.001"],
        cwd=REPO, env={**__import__("os").environ, "STEERPOSER_ZENOH_ROUTER": endpoint_a})
    try:
        assert wait_for(lambda: len(acked_ids(acked)) >= 300, timeout=60), \
            "nothing crossed the mesh before the cut"
        proxy.cut()
        at_cut = len(acked_ids(acked))
        time.sleep(2.0)   # down for longer than a retry: the producer must re-send
        assert len(acked_ids(acked)) == at_cut, "acknowledgements crossed a cut link"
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
