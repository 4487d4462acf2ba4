"""Bus access (issue 8, item 4): with zenoh/router.json5, only authenticated clients join
the bus and only the `steerposer` user may publish events, acknowledge them or serve.

Everything is real: the router loads the shipped config file itself (with a credentials
file made by `python -m spine.router --make-credentials`), event_log runs as a
process, and every client is its own Zenoh session over 127.0.0.1.
"""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
from schemas.events import RatingSubmitted
from schemas.log import QUERY_KEY, STATUS_KEY, LogStatus, QueryReply, QueryRequest, StatusRequest
from schemas.sim import EXECUTE_KEY, ExecuteReply, ExecuteRequest
from spine.bus import ACK_PREFIX, Bus
from spine.errors import Unavailable
from spine.router import make_credentials
from spine.settings import CommonSettings
from tests.conftest import REPO, free_port

ROUTER_CONFIG = REPO / "zenoh" / "router.json5"
STEERPOSER = str(Path(sys.executable).parent / "steerposer")


@pytest.fixture
def secrets_dir(tmp_path) -> Path:
    d = tmp_path / "secrets"
    make_credentials(d)
    return d


@pytest.fixture
def zenoh_router(monkeypatch, data_dir, secrets_dir):
    """Overrides conftest's router: the shipped authenticated config. The environment is
    that of an authorised service, so `service(...)` processes log in as `steerposer`."""
    from spine.bus import open_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER", endpoint)
    monkeypatch.setenv("STEERPOSER_ZENOH_USER", "steerposer")
    monkeypatch.setenv("STEERPOSER_ZENOH_PASSWORD_FILE", str(secrets_dir / "steerposer.password"))
    session = open_router(CommonSettings(zenoh_router=endpoint, zenoh_router_config=ROUTER_CONFIG,
                                         zenoh_credentials_file=secrets_dir / "credentials.txt"))
    yield endpoint
    session.close()


def as_user(endpoint, user=None, password=None, password_file=None) -> CommonSettings:
    return CommonSettings(zenoh_router=endpoint, zenoh_user=user, zenoh_password=password,
                          zenoh_password_file=password_file)


def stored_sources(bus) -> dict[str, int]:
    rows = bus.request(QUERY_KEY, QueryRequest(
        sql="select source, count(*) from events where type = 'rating_submitted' group by 1"),
        QueryReply, timeout=10).rows
    return dict(rows)


def test_only_authenticated_clients_join_and_only_services_publish(
        zenoh_router, bus, service, secrets_dir):
    service("event_log", alive="event_log", bus=bus)
    attempts = {}

    # 1. no credentials, a wrong password, an unknown user: the router refuses the session
    for who, settings in {
        "anonymous": as_user(zenoh_router),
        "wrong_password": as_user(zenoh_router, "steerposer", "not-the-password"),
        "unknown_user": as_user(zenoh_router, "mallory", "whatever"),
    }.items():
        t = time.monotonic()
        with pytest.raises(Unavailable, match="credentials"):
            Bus.open(who, settings, connect_timeout=1.5)
        assert time.monotonic() - t < 5
        attempts[who] = 1

    # 2. an authenticated viewer can read, but what it puts on event keys never arrives
    viewer = Bus.open("viewer", as_user(zenoh_router, "viewer",
                                        password_file=secrets_dir / "viewer.password"),
                      durable=False, connect_timeout=5)
    try:
        assert "event_log" in viewer.alive_services()
        assert viewer.request(STATUS_KEY, StatusRequest(), LogStatus, timeout=10).events >= 0
        for i in range(50):
            ev = RatingSubmitted(source="viewer", user_id="victim", score=1, origin="import",
                                 query=f"q{i}")
            viewer.publish_raw("steerposer/events/rating_submitted/victim",
                               ev.model_dump_json().encode())
        attempts["viewer"] = 50
        # control requests are not routed to a viewer (nobody serves them, as far as it sees)
        bus.serve(EXECUTE_KEY, ExecuteRequest, lambda r: pytest.fail("viewer reached sim"))
        with pytest.raises(Unavailable):
            viewer.request(EXECUTE_KEY,
                           ExecuteRequest(episode_id="ep-1", waypoints=[{"position": [0, 0, 0.5]}]),
                           ExecuteReply, timeout=3, grace=0.5)
        # a viewer can't impersonate a service: its queryable is never asked
        viewer.serve(KEY_ALPHA, AlphaRequest, lambda r: AlphaReply(user_id=r.user_id, alphas=[]))
        viewer.declare_alive("calibrator")
        time.sleep(0.5)
        with pytest.raises(Unavailable):
            bus.request(KEY_ALPHA, AlphaRequest(user_id="victim"), AlphaReply, timeout=3,
                        grace=0.5)
        assert "calibrator" not in bus.alive_services()
    finally:
        viewer.close()

    # 3. the authorised client's events are stored; nobody else's are
    for i in range(20):
        bus.publish(RatingSubmitted(source="authorised", user_id="victim", score=1,
                                    origin="import", query=f"ok{i}"))
    assert bus.flush(20)
    time.sleep(1.0)  # anything the viewer got through would be in by now
    stored = stored_sources(bus)
    assert stored == {"authorised": 20}, stored
    accepted = sum(n for s, n in stored.items() if s != "authorised")
    print("\nAUTH " + json.dumps({"refused_sessions": len([k for k in attempts if k != "viewer"]),
                                  "unauthorised_publishes": attempts["viewer"],
                                  "unauthorised_accepted": accepted}))


def test_a_forged_ack_does_not_make_a_producer_drop_an_event(
        zenoh_router, bus, service, secrets_dir):
    """An ack tells a producer to forget an event. A viewer who could put one on a
    producer's ack key could make it lose ratings while event_log is down."""
    producer = Bus.open("producer", retry_base=0.2, retry_cap=0.5)
    viewer = Bus.open("viewer", as_user(zenoh_router, "viewer",
                                        password_file=secrets_dir / "viewer.password"),
                      durable=False, connect_timeout=5)
    try:
        ev = RatingSubmitted(source="producer", user_id="victim", score=-1, origin="import")
        producer.publish(ev)  # event_log is not running: the event waits in the outbox
        assert producer.ack_key.startswith(ACK_PREFIX)
        for _ in range(5):
            viewer.session.put(producer.ack_key, json.dumps({"ok": [ev.event_id],
                                                             "rejected": {}}).encode())
            time.sleep(0.1)
        time.sleep(0.5)
        assert producer.pending == 1, "a viewer's forged ack was taken"
        service("event_log", alive="event_log", bus=bus)
        assert producer.flush(30)
        assert stored_sources(bus) == {"producer": 1}
    finally:
        viewer.close()
        producer.close()


def test_cli_logs_in_with_the_password_file_and_says_so_when_refused(
        zenoh_router, bus, service, secrets_dir):
    service("event_log", alive="event_log", bus=bus)
    env = os.environ.copy()
    ok = subprocess.run([STEERPOSER, "status", "--json"], capture_output=True, text=True,
                        env=env, timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["services"]["event_log"] == "alive"
    env.pop("STEERPOSER_ZENOH_PASSWORD_FILE")
    env["STEERPOSER_CLI_CONNECT_TIMEOUT"] = "1.5"
    t = time.monotonic()
    refused = subprocess.run([STEERPOSER, "rate", "ep-1", "--user", "x", "--score", "like"],
                             capture_output=True, text=True, env=env, timeout=60)
    assert refused.returncode == 1
    assert "credentials" in refused.stderr and "Traceback" not in refused.stderr
    assert time.monotonic() - t < 15
    env["STEERPOSER_ZENOH_PASSWORD_FILE"] = str(secrets_dir / "missing.password")
    unreadable = subprocess.run([STEERPOSER, "status"], capture_output=True, text=True,
                                env=env, timeout=60)
    assert unreadable.returncode == 1 and "cannot read" in unreadable.stderr
    assert "Traceback" not in unreadable.stderr


def test_router_refuses_to_start_with_auth_but_no_credentials(tmp_path):
    port = free_port()
    r = subprocess.run([sys.executable, "-m", "spine.router", "--listen",
                        f"tcp/127.0.0.1:{port}", "--config", str(ROUTER_CONFIG),
                        "--credentials", str(tmp_path / "missing.txt")],
                       capture_output=True, text=True, timeout=30, cwd=REPO)
    assert r.returncode == 1 and "credentials file" in r.stderr


def test_make_credentials_is_private_random_and_stable(tmp_path):
    d = tmp_path / "s"
    first = make_credentials(d).read_text()
    lines = dict(line.split(":", 1) for line in first.splitlines())
    assert set(lines) == {"steerposer", "viewer"}
    assert all(len(p) >= 24 for p in lines.values()) and len(set(lines.values())) == 2
    assert (d / "viewer.password").read_text().strip() == lines["viewer"]
    assert oct((d / "credentials.txt").stat().st_mode & 0o777) == "0o600"
    assert make_credentials(d).read_text() == first  # a restart keeps the passwords
    assert make_credentials(tmp_path / "other").read_text() != first


def test_compose_turns_authentication_on():
    from tests.spine.test_compose import config

    r = config(REPO / "compose.yaml")
    assert r.returncode == 0, r.stderr
    services = json.loads(r.stdout)["services"]
    router = services["router"]
    assert router["command"][:2] == ["-c", "/zenoh/router.json5"]
    assert not any("plugins/rest" in c for c in router["command"]), "REST bypasses auth"
    mounts = {v["target"]: v for v in router["volumes"]}
    assert Path(mounts["/zenoh/router.json5"]["source"]) == ROUTER_CONFIG
    assert "/secrets" in mounts
    assert router["depends_on"]["credentials"]["condition"] == "service_completed_successfully"
    assert "--make-credentials" in services["credentials"]["command"]
    for name in ("event_log", "llm_steer", "sim", "calibrator", "planner"):
        env = services[name]["environment"]
        assert env["STEERPOSER_ZENOH_USER"] == "steerposer"
        assert env["STEERPOSER_ZENOH_PASSWORD_FILE"] == "/secrets/steerposer.password"
        assert "STEERPOSER_ZENOH_PASSWORD" not in env
        assert any(v["target"] == "/secrets" and v.get("read_only") for v in
                   services[name]["volumes"])


def test_loopback_default_has_no_authentication():
    s = CommonSettings(_env_file=None)
    assert s.zenoh_router.startswith("tcp/127.0.0.1") and s.zenoh_router_config is None
    assert s.zenoh_user is None and s.zenoh_secret() is None


def test_an_edge_router_admits_only_services_and_joins_them_to_the_main_router(
        zenoh_router, secrets_dir):
    """A second router with zenoh/router-edge.json5, joined to the main (authenticated)
    router as the services' user: services on either side see each other (liveliness
    both ways) and an event put at the edge reaches a subscriber at the main router
    (whose access control lets the `steerposer` user publish); a viewer cannot log in
    at the edge."""
    from spine.bus import open_router

    edge_endpoint = f"tcp/127.0.0.1:{free_port()}"
    edge = open_router(CommonSettings(
        zenoh_router=edge_endpoint, zenoh_router_peers=[zenoh_router],
        zenoh_router_config=REPO / "zenoh" / "router-edge.json5",
        zenoh_credentials_file=secrets_dir / "credentials-steerposer.txt",
        zenoh_user="steerposer", zenoh_password_file=secrets_dir / "steerposer.password"))
    service_pw = secrets_dir / "steerposer.password"
    main = Bus.open("main", as_user(zenoh_router, "steerposer", password_file=service_pw),
                    durable=False, connect_timeout=5)
    far = Bus.open("far", as_user(edge_endpoint, "steerposer", password_file=service_pw),
                   durable=False, connect_timeout=5)
    try:
        main.declare_alive("main-side")
        far.declare_alive("far-side")
        assert far.wait_alive("main-side", timeout=10) and main.wait_alive("far-side", timeout=10)
        got: list[bytes] = []
        main.session.declare_subscriber("steerposer/events/**",
                                        lambda s: got.append(s.payload.to_bytes()))

        def put_and_look():  # until the subscription has reached the edge router
            far.session.put("steerposer/events/x/y", b"from the edge")
            return wait_until(lambda: bool(got), timeout=0.3)

        assert wait_until(put_and_look, timeout=15), "nothing from the edge arrived"
        assert set(got) == {b"from the edge"}
        with pytest.raises(Unavailable):
            Bus.open("viewer", as_user(edge_endpoint, "viewer",
                                       password_file=secrets_dir / "viewer.password"),
                     durable=False, connect_timeout=1)
    finally:
        far.close()
        main.close()
        edge.close()


def wait_until(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False
