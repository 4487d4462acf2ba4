"""The bus over a real router: request/reply, errors, liveliness, durable publish."""
import threading
import time

import pytest
from pydantic import BaseModel

from schemas.events import AlphaUpdated, RatingSubmitted
from spine.bus import Bus
from spine.errors import RequestFailed, ServiceError, Unavailable


class Double(BaseModel):
    x: int


class Doubled(BaseModel):
    y: int


def serve_double(bus):
    def handler(req):
        if req.x < 0:
            raise ServiceError("negative", "x must be >= 0")
        if req.x == 13:
            raise RuntimeError("unlucky")
        return Doubled(y=2 * req.x)

    bus.serve("test/double", Double, handler)


def test_request_reply_and_error_replies(zenoh_router):
    server, client = Bus.open("server", durable=False), Bus.open("client", durable=False)
    try:
        serve_double(server)
        assert client.request("test/double", Double(x=21), Doubled).y == 42
        with pytest.raises(RequestFailed) as e:
            client.request("test/double", Double(x=-1), Doubled)
        assert e.value.code == "negative"
        with pytest.raises(RequestFailed) as e:  # a crashing handler is an error reply
            client.request("test/double", Double(x=13), Doubled)
        assert e.value.code == "internal" and "unlucky" in e.value.message
        # a malformed request never reaches the handler
        from schemas.events import StrictModel

        class Wrong(StrictModel):
            x: str

        with pytest.raises(RequestFailed) as e:
            client.request("test/double", Wrong(x="nope"), Doubled)
        assert e.value.code == "bad_request"
        assert client.request("test/double", Double(x=2), Doubled).y == 4  # still serving
    finally:
        server.close()
        client.close()


def test_a_handler_whose_own_request_fails_passes_the_reason_on_without_a_traceback(
        zenoh_router, caplog):
    """A planner's curve handler asking a stopping llm_steer: the caller gets the
    downstream code, and the service logs one line, not a traceback of an 'internal'."""
    far, near, client = (Bus.open(n, durable=False) for n in ("far", "near", "client"))
    try:
        def refuse(req):
            raise ServiceError("stopping", "far is stopping")
        far.serve("test/far", Double, refuse)
        near.serve("test/near", Double, lambda req: near.request("test/far", req, Doubled))
        near.serve("test/nowhere", Double,
                   lambda req: near.request("test/nobody", req, Doubled, grace=0.3))
        with caplog.at_level("WARNING", logger="steerposer.bus"):
            with pytest.raises(RequestFailed) as e:
                client.request("test/near", Double(x=1), Doubled)
            assert (e.value.code, e.value.message) == ("stopping", "far is stopping")
            with pytest.raises(RequestFailed) as e:
                client.request("test/nowhere", Double(x=1), Doubled)
            assert e.value.code == "unavailable" and "test/nobody" in e.value.message
        assert "Traceback" not in caplog.text
        assert "test/near could not be answered" in caplog.text
    finally:
        for b in (far, near, client):
            b.close()


def test_nobody_serving_is_unavailable_not_a_hang(bus):
    t = time.monotonic()
    with pytest.raises(Unavailable):
        bus.request("test/nobody", Double(x=1), Doubled, grace=0.3)
    assert time.monotonic() - t < 3


def test_slow_handler_times_out(zenoh_router):
    server, client = Bus.open("server", durable=False), Bus.open("client", durable=False)
    try:
        server.serve("test/slow", Double, lambda r: (time.sleep(3), Doubled(y=1))[1])
        t = time.monotonic()
        with pytest.raises(TimeoutError):
            client.request("test/slow", Double(x=1), Doubled, timeout=0.5)
        assert time.monotonic() - t < 2.5
    finally:
        server.close()
        client.close()


def test_liveliness_follows_the_session(zenoh_router):
    watcher = Bus.open("watcher", durable=False)
    svc = Bus.open("thing", durable=False)
    svc.declare_alive()
    assert watcher.wait_alive("thing", timeout=5)
    assert "thing" in watcher.alive_services()
    svc.close()
    deadline = time.monotonic() + 5
    while watcher.is_alive("thing") and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not watcher.is_alive("thing")
    watcher.close()


def test_typed_subscribe_skips_malformed_and_delivers_by_type(zenoh_router):
    pub = Bus.open("pub", durable=False)
    sub = Bus.open("sub", durable=False)
    got, done = [], threading.Event()

    def handler(ev):
        got.append(ev)
        if len(got) == 2:
            done.set()

    sub.subscribe([RatingSubmitted], handler)
    time.sleep(0.3)
    pub.publish_raw("steerposer/events/rating_submitted/u", b"{broken")
    pub.publish(AlphaUpdated(source="pub", user_id="u", concept="healthiness", alpha=1.0,
                             n_ratings=3))  # other type: not delivered
    pub.publish(RatingSubmitted(source="pub", user_id="u", score=1))
    pub.publish(RatingSubmitted(source="pub", user_id="u", score=-1))
    assert done.wait(5)
    assert [e.score for e in got] == [1, -1]
    pub.close()
    sub.close()


def test_publish_without_a_log_stays_pending(bus):
    bus.publish(RatingSubmitted(source="test", user_id="u", score=1))
    assert not bus.flush(timeout=1.0)
    assert bus.pending == 1
    with pytest.raises(TimeoutError):
        bus.publish(RatingSubmitted(source="test", user_id="u", score=1), wait=0.5)


def test_a_cancel_also_stops_a_request_waiting_to_be_sent_again(zenoh_router):
    """A request whose server went away (no reply: the route was lost) waits, with
    ``retry_lost``, for a server to send it again; a cancel_requests() then must end it
    at once with Cancelled, not leave it to wait out its retry time (a stopping planner
    closed its episode without its recordings so: the resent model call hung on)."""
    from spine.errors import Cancelled

    server, client = Bus.open("server", durable=False), Bus.open("client", durable=False)
    arrived, release = threading.Event(), threading.Event()

    def hang(req):
        arrived.set()
        release.wait(30)
        return Doubled(y=0)

    outcome: dict = {}

    def ask():
        t = time.monotonic()
        try:
            client.request("test/hang", Double(x=1), Doubled, timeout=60, retry_lost=30)
        except Exception as e:   # noqa: BLE001 - the test looks at what it was
            outcome["error"] = e
        outcome["took"] = time.monotonic() - t

    try:
        server.serve("test/hang", Double, hang)
        asking = threading.Thread(target=ask)
        asking.start()
        assert arrived.wait(10), "the request never reached the server"
        server.close()              # the route is lost: no reply will come
        time.sleep(1.0)             # the client is now waiting to send it again
        assert asking.is_alive(), outcome
        cancelled_at = time.monotonic()
        assert client.cancel_requests("test/") == 1
        asking.join(10)
        assert not asking.is_alive(), "the cancel did not stop the request"
        assert isinstance(outcome.get("error"), Cancelled), outcome
        assert time.monotonic() - cancelled_at < 2.0
    finally:
        release.set()
        server.close()
        client.close()
