"""The bus: the one module through which every SteerPoser process talks Zenoh.

No service touches raw Zenoh payloads. What this module gives:

- :meth:`Bus.open` — a session from :class:`~spine.settings.CommonSettings`
  (client of the router at ``STEERPOSER_ZENOH_ROUTER``, multicast and gossip scouting off,
  loopback listen endpoints).
- :meth:`Bus.publish` — *durable* publication of an event on
  ``steerposer/events/<type>/<episode|user>``. Zenoh pub/sub is not durable, so every
  event goes into an outbox and is re-sent until the event log acknowledges it on
  ``steerposer/log/ack/<this session>``; the log dedups on ``event_id`` so retries are
  harmless. :meth:`Bus.flush` waits for the outbox to drain.
- :meth:`Bus.subscribe` — typed events delivered to a handler on a worker thread
  (Zenoh's callback threads only enqueue).
- :meth:`Bus.serve` / :meth:`Bus.request` — typed request/reply over queryables, with
  error replies ``{"code", "message"}`` that become :class:`RequestFailed`.
- :meth:`Bus.declare_alive` / :meth:`Bus.alive_services` — liveliness tokens on
  ``steerposer/alive/<service>``; :meth:`Bus.claim_robot` / :meth:`Bus.robots` — a robot's
  processes on ``steerposer/alive/robots/<robot>/<role>/<claim>`` (one holder per id).
- :meth:`Bus.run_forever` — a service's life until SIGINT/SIGTERM, and its orderly stop:
  a ``steerposer/stopping/<instance>`` token while it finishes and flushes what it owes
  (the event log and the local router stay up while such tokens exist,
  :func:`linger_while_stopping`).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import queue
import signal
import threading
import time
import traceback
import uuid
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar, cast

from pydantic import BaseModel, ValidationError

import zenoh
from schemas.events import (
    EventBase,
    EventError,
    describe_validation_error,
    parse_event,
)
from spine.errors import Cancelled, Conflict, RequestFailed, ServiceError, Unavailable
from spine.settings import CommonSettings

log = logging.getLogger("steerposer.bus")

EVENTS_PREFIX = "steerposer/events"
ACK_PREFIX = "steerposer/log/ack"
ALIVE_PREFIX = "steerposer/alive"
#: A process that is stopping holds a liveliness token here until its bus is closed.
STOPPING_PREFIX = "steerposer/stopping"
#: A robot's sim and planner each hold ``<ROBOTS_ALIVE>/<robot>/<role>/<claim>``.
ROBOTS_ALIVE = f"{ALIVE_PREFIX}/robots"
#: An `ask` that picked a free robot holds ``<ROBOTS_RESERVED>/<robot>/<claim>`` until it
#: ends, so that a second `ask` at the same moment picks another robot.
ROBOTS_RESERVED = "steerposer/reserved/robots"
MAX_REQUEST_BYTES = 4_000_000

M = TypeVar("M", bound=BaseModel)


# --------------------------------------------------------------------------------------
# Keys and config
# --------------------------------------------------------------------------------------
def event_key(event: EventBase) -> str:
    return f"{EVENTS_PREFIX}/{event.type}/{event.routing_key}"


def zenoh_config(settings: CommonSettings, mode: str | None = None,
                 listen: Sequence[str] | None = None,
                 connect: Sequence[str] | None = None,
                 base: zenoh.Config | None = None,
                 connect_timeout: float | None = None) -> zenoh.Config:
    """A Zenoh config that stays on the configured endpoints and never scouts.

    ``base``: a config to start from (the router's authentication and access control).
    ``connect_timeout``: a client gives up opening after this many seconds (None: it
    keeps trying for ever, what services want).
    """
    mode = mode or settings.zenoh_mode
    conf = base if base is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if connect is None:
        connect = [settings.zenoh_router] if mode != "router" else []
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "client":
        # A client keeps trying to reach its router instead of failing at open, so
        # services can start in any order (compose starts them concurrently).
        # A CLI call instead must say that it cannot reach the router (down, or it
        # refused our credentials: Zenoh reports both as a connect timeout).
        if connect_timeout is None:
            conf.insert_json5("connect/timeout_ms", "-1")
            conf.insert_json5("connect/exit_on_failure", "false")
        else:
            conf.insert_json5("connect/timeout_ms", str(max(1, int(connect_timeout * 1000))))
            conf.insert_json5("connect/exit_on_failure", "true")
    if listen is None:
        listen = [] if mode == "client" else settings.zenoh_listen
    if mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    password = settings.zenoh_secret()
    if settings.zenoh_user and password:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(settings.zenoh_user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


def _error_payload(code: str, message: str) -> bytes:
    return json.dumps({"code": code, "message": message[:4000]}).encode()


def _decode_error(payload: bytes) -> RequestFailed:
    try:
        body = json.loads(payload)
        return RequestFailed(str(body.get("code", "error")), str(body.get("message", "")))
    except (ValueError, AttributeError):
        return RequestFailed("error", payload.decode("utf-8", "replace")[:4000])


class _RouteLost(Unavailable):
    """A server was there when the request went out, and no reply came back."""


@dataclass(eq=False)
class _InFlight:
    """A request being waited for, until it returns (resends included): what
    :meth:`Bus.cancel_requests` stops. ``cancelled`` is set before the token is, so a
    reply stream that ends because of the cancel is never taken for a lost route."""
    key: str
    token: zenoh.CancellationToken
    cancelled: threading.Event


# --------------------------------------------------------------------------------------
# The outbox: what makes publish durable
# --------------------------------------------------------------------------------------
@dataclass
class _Pending:
    key: str
    payload: bytes
    first_sent: float
    last_sent: float
    attempts: int


class _Outbox:
    """Events sent but not yet acknowledged by the event log, in publication order."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.items: OrderedDict[str, _Pending] = OrderedDict()
        self.cond = threading.Condition()
        self.rejected: dict[str, str] = {}
        self.last_ack = 0.0

    def add(self, event_id: str, item: _Pending, timeout: float | None) -> None:
        with self.cond:
            if not self.cond.wait_for(lambda: len(self.items) < self.capacity, timeout):
                raise TimeoutError(
                    f"outbox full ({self.capacity} unacknowledged events): is event_log up?")
            self.items[event_id] = item

    def ack(self, ok: Iterable[str], rejected: dict[str, str]) -> None:
        with self.cond:
            self.last_ack = time.monotonic()
            for eid in ok:
                self.items.pop(eid, None)
            for eid, why in rejected.items():
                if self.items.pop(eid, None) is not None:
                    self.rejected[eid] = why
                    log.error("event %s rejected by event_log: %s", eid, why)
            self.cond.notify_all()

    def due(self, now: float, base: float, cap: float) -> list[tuple[str, _Pending]]:
        """Events to send again.

        While acknowledgements are flowing the log is alive and just behind: re-sending
        then only adds load, so only events unacknowledged for ``cap`` go again (a
        sample lost while the log restarted). When acks stop, back off from ``base``.
        """
        with self.cond:
            acks_flowing = now - self.last_ack < base
            out = []
            for eid, p in self.items.items():
                wait = cap if acks_flowing else min(cap, base * (2 ** min(p.attempts - 1, 6)))
                if now - p.last_sent >= wait:
                    out.append((eid, p))
            return out

    def wait_empty(self, timeout: float | None) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: not self.items, timeout)

    def __len__(self) -> int:
        with self.cond:
            return len(self.items)


# --------------------------------------------------------------------------------------
# The bus
# --------------------------------------------------------------------------------------
_OPEN_BUSES: weakref.WeakSet[Bus] = weakref.WeakSet()


def _close_open_buses() -> None:
    # zenoh-python runs each Python callback (subscribers, queryables) on a non-daemon
    # Python thread that lives until its session closes: a process that exits with a Bus
    # still open hangs for ever in the interpreter's join of those threads (a test that
    # forgot `bus.close()` hung pytest after its summary). Close them first.
    for bus in list(_OPEN_BUSES):
        with contextlib.suppress(Exception):
            bus.close()


# threading's own exit hooks run before non-daemon threads are joined (atexit's after).
getattr(threading, "_register_atexit", atexit.register)(_close_open_buses)


class Bus:
    """A Zenoh session plus SteerPoser's conventions on top of it. Thread-safe."""

    def __init__(self, session: zenoh.Session, service: str, settings: CommonSettings,
                 *, durable: bool = True, retry_base: float = 0.5, retry_cap: float = 5.0,
                 outbox_capacity: int = 200_000):
        self.session = session
        self.service = service
        self.settings = settings
        self.durable = durable
        self.instance_id = f"{service}-{uuid.uuid4().hex[:10]}"
        self.ack_key = f"{ACK_PREFIX}/{self.instance_id}"
        self._outbox = _Outbox(outbox_capacity)
        self._retry_base = retry_base
        self._retry_cap = retry_cap
        self._closing = threading.Event()
        self._resources: list[Any] = []
        self._threads: list[threading.Thread] = []
        #: the workers' inboxes: close() puts a wake-up (None) in each, so they end at
        #: once instead of at their next poll
        self._inboxes: list[queue.Queue] = []
        self._queriers: dict[str, zenoh.Querier] = {}
        self._tokens: list[Any] = []
        #: requests in flight: (key, cancellation token), for cancel_requests
        self._inflight: set[_InFlight] = set()
        self._inflight_lock = threading.Lock()
        self._ack_sub = None
        #: Called with the ids of events the log has just acknowledged (tests use it).
        self.on_ack: Callable[[list[str]], None] | None = None
        if durable:
            self._ack_sub = session.declare_subscriber(self.ack_key, self._on_ack)
            self._start_thread(self._retry_loop, "outbox-retry")
        _OPEN_BUSES.add(self)

    # -- construction ----------------------------------------------------------------
    @classmethod
    def open(cls, service: str, settings: CommonSettings | None = None, *,
             connect_timeout: float | None = None, **kw) -> Bus:
        """Open a session. ``connect_timeout`` (s): raise :class:`Unavailable` when the
        router can't be reached (or refuses the credentials) in time; None: wait."""
        settings = settings or CommonSettings()
        try:
            session = zenoh.open(zenoh_config(settings, connect_timeout=connect_timeout))
        except zenoh.ZError as e:
            if connect_timeout is None:
                raise
            who = f" as user {settings.zenoh_user!r}" if settings.zenoh_user else ""
            raise Unavailable(
                f"cannot reach the Zenoh router at {settings.zenoh_router}{who} within "
                f"{connect_timeout:g}s: it is not running, or it requires other credentials "
                f"(STEERPOSER_ZENOH_USER / STEERPOSER_ZENOH_PASSWORD[_FILE]) ({e})") from None
        return cls(session, service, settings, **kw)

    def _start_thread(self, target: Callable[[], None], name: str) -> threading.Thread:
        t = threading.Thread(target=target, name=f"{self.service}-{name}", daemon=True)
        t.start()
        self._threads.append(t)
        return t

    # -- durable publication -----------------------------------------------------------
    def publish(self, event: EventBase, *, wait: float | None = None) -> None:
        """Publish ``event``; the outbox re-sends it until the event log acknowledges it.

        ``wait``: seconds to block for the acknowledgement (``None``: don't wait;
        use :meth:`flush` to wait for everything).
        """
        if not isinstance(event, EventBase):
            raise TypeError(f"publish takes an event model, got {type(event).__name__}")
        key = event_key(event)
        payload = event.model_dump_json().encode()
        now = time.monotonic()
        if self.durable:
            self._outbox.add(event.event_id, _Pending(key, payload, now, now, 1), timeout=60)
        self._put(key, payload)
        if wait is not None and not self.flush(wait):
            raise TimeoutError(f"event {event.event_id} not acknowledged within {wait}s "
                               "(is event_log running?)")

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put bytes on a key with no validation and no retry. For fault/fuzz tests only."""
        self._put(key, payload)

    def _put(self, key: str, payload: bytes) -> None:
        # A plain put, not a declared publisher per key: event keys carry episode ids, so
        # nearly every episode's events are new keys, and declaring a publisher for each
        # made every process and the router track them: acknowledged throughput fell from
        # 2,300 to 90 events/s over 15,000 events (bench/bench_soak.py; puts stay flat at
        # 17,000-29,000/s). BLOCK: under congestion wait instead of dropping the sample.
        self.session.put(key, payload, attachment=self.ack_key.encode(),
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            body = json.loads(sample.payload.to_bytes())
            self._outbox.ack(body.get("ok", []), body.get("rejected", {}))
            if self.on_ack is not None:
                self.on_ack(list(body.get("ok", [])))
        except Exception:  # an ack we can't read is just not an ack
            log.warning("unreadable ack on %s", sample.key_expr)

    def _retry_loop(self) -> None:
        while not self._closing.wait(0.1):
            for eid, p in self._outbox.due(time.monotonic(), self._retry_base, self._retry_cap):
                if self._closing.is_set():
                    return
                p.attempts += 1
                p.last_sent = time.monotonic()
                try:
                    self._put(p.key, p.payload)
                except Exception as e:  # session closing, keep the event pending
                    log.debug("retry of %s failed: %s", eid, e)

    def flush(self, timeout: float | None = 10.0) -> bool:
        """Wait until every event published so far is acknowledged (True) or time out."""
        return self._outbox.wait_empty(timeout)

    @property
    def pending(self) -> int:
        return len(self._outbox)

    @property
    def rejected(self) -> dict[str, str]:
        return dict(self._outbox.rejected)

    # -- subscription ----------------------------------------------------------------------
    def subscribe(self, types: Sequence[type[EventBase]] | None,
                  handler: Callable[[EventBase], None], *,
                  key_suffix: str = "**") -> None:
        """Call ``handler(event)`` for every event of ``types`` (None: all), on one thread.

        Malformed samples are logged and skipped (the event log records them as errors).
        """
        inbox: queue.Queue = queue.Queue()
        self._inboxes.append(inbox)
        names = [t.model_fields["type"].default for t in types] if types else [None]

        def on_sample(sample: zenoh.Sample) -> None:
            inbox.put(sample.payload.to_bytes())

        for name in names:
            key = f"{EVENTS_PREFIX}/{name}/{key_suffix}" if name else f"{EVENTS_PREFIX}/**"
            self._resources.append(self.session.declare_subscriber(key, on_sample))

        def worker() -> None:
            while not self._closing.is_set():
                try:
                    raw = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                if raw is None:       # close()'s wake-up
                    continue
                try:
                    event = parse_event(raw)
                except EventError as e:
                    log.warning("%s: skipped malformed event: %s", self.service, e)
                    continue
                try:
                    handler(event)
                except Exception:
                    log.error("%s: handler failed on %s %s:\n%s", self.service, event.type,
                              event.event_id, traceback.format_exc())

        self._start_thread(worker, "subscriber")

    # -- the event log's side of the protocol -------------------------------------------
    def subscribe_raw_events(self, callback: Callable[[bytes, str, str | None], None]) -> None:
        """``callback(payload, key_expr, ack_key)`` for every sample on steerposer/events/**.

        Only the event log uses this: it must see malformed payloads to record them.
        The callback runs on Zenoh's thread: it must only enqueue.
        """
        def on_sample(sample: zenoh.Sample) -> None:
            att = sample.attachment
            ack = att.to_bytes().decode("utf-8", "replace") if att is not None else None
            callback(sample.payload.to_bytes(), str(sample.key_expr), ack)

        self._resources.append(self.session.declare_subscriber(f"{EVENTS_PREFIX}/**",
                                                               on_sample))

    def send_ack(self, ack_key: str, ok: list[str], rejected: dict[str, str]) -> None:
        """Tell a producer which of its events are stored (or rejected for good)."""
        if not ack_key.startswith(ACK_PREFIX + "/") or "*" in ack_key or "$" in ack_key:
            return  # not an ack key of ours: never put on arbitrary keys
        self.session.put(ack_key, json.dumps({"ok": ok, "rejected": rejected}).encode())

    def announce(self, event: EventBase) -> None:
        """Put an already-stored event on its key for live subscribers (no outbox)."""
        self.session.put(event_key(event), event.model_dump_json().encode())

    # -- request / reply ---------------------------------------------------------------
    def serve(self, key: str, request_model: type[M],
              handler: Callable[[M], BaseModel | Iterable[BaseModel]], *,
              workers: int = 1, stream: bool = False, complete: bool = False) -> None:
        """Answer queries on ``key`` with ``handler``; errors become error replies.

        ``stream=True``: the handler returns an iterable; each item is one reply.
        ``workers``: how many queries are handled at once (1 = strictly in order).
        ``complete``: this answer is the whole answer, so a ``request(..., one=True)`` is
        sent to one such server only (several planners serve the decision curve).
        """
        inbox: queue.Queue = queue.Queue()
        self._inboxes.append(inbox)
        self._resources.append(self.session.declare_queryable(key, inbox.put,
                                                              complete=complete))

        def answer(query: zenoh.Query) -> None:
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b"{}"
                if len(raw) > MAX_REQUEST_BYTES:
                    raise ServiceError("too_large", f"request is {len(raw)} bytes, over "
                                       f"{MAX_REQUEST_BYTES}")
                try:
                    request = request_model.model_validate_json(raw or b"{}")
                except ValidationError as e:
                    raise ServiceError("bad_request", describe_validation_error(e)) from None
                result = handler(request)
                # a BaseModel is itself iterable (its fields): say which one this is
                items = (cast("Iterable[BaseModel]", result) if stream
                         else [cast(BaseModel, result)])
                for item in items:
                    query.reply(key, item.model_dump_json().encode())
            except ServiceError as e:
                query.reply_err(_error_payload(e.code, e.message))
            except (RequestFailed, Unavailable, TimeoutError) as e:
                # a request the handler made failed (refused, nobody there, no answer in
                # time): not a bug here, so no traceback; the caller gets the reason
                if isinstance(e, RequestFailed):
                    code, message = e.code, e.message
                else:
                    code = "unavailable" if isinstance(e, Unavailable) else "timeout"
                    message = str(e)
                log.warning("%s: %s could not be answered: %s", self.service, key, e)
                query.reply_err(_error_payload(code, message))
            except Exception as e:  # never let a handler kill the service
                log.error("%s: handler for %s failed:\n%s", self.service, key,
                          traceback.format_exc())
                query.reply_err(_error_payload("internal", f"{type(e).__name__}: {e}"))
            finally:
                query.drop()

        def worker() -> None:
            while not self._closing.is_set():
                try:
                    query = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                if query is None:     # close()'s wake-up
                    continue
                try:
                    answer(query)
                except Exception:  # replying itself failed (client gone): keep serving
                    log.warning("%s: could not reply on %s", self.service, key)

        for _ in range(max(1, workers)):
            self._start_thread(worker, f"serve-{key.rsplit('/', 1)[-1]}")

    def _querier(self, key: str, timeout: float) -> zenoh.Querier:
        q = self._queriers.get(key)
        if q is None:
            q = self.session.declare_querier(
                key, target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout)
            self._queriers[key] = q
        return q

    def _matching(self, key: str, grace: float, cancel: _InFlight | None = None) -> bool:
        """Whether a queryable serves ``key``; waits up to ``grace`` for routes to settle
        (not after ``cancel`` is cancelled)."""
        q = self._querier(key, self.settings.request_timeout)
        deadline = time.monotonic() + grace
        while True:
            if cancel is not None and cancel.cancelled.is_set():
                return False
            # zenoh 1.10's stub types matching_status as bool; it is a MatchingStatus
            if q.matching_status.matching:  # type: ignore[attr-defined]
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)

    def request_stream(self, key: str, request: BaseModel, reply_model: type[M], *,
                       timeout: float | None = None, grace: float = 1.0,
                       retry_lost: float = 0.0, one: bool = False) -> Iterator[M]:
        """Send ``request`` and yield every reply, parsed as ``reply_model``.

        ``one``: to a single server of ``key`` among several that serve it ``complete``.

        ``retry_lost`` (s): a request that found a server but got no reply at all, and
        not for lack of time (the route to the server was lost: the link between two
        routers cut, or the server gone), is sent again once a server is reachable, for
        up to this long. Only for requests that may run twice with no harm (a model's
        generate or choose: the same answer); never for ``sim/execute``. 0 (default):
        :class:`Unavailable` at once.
        """
        give_up = time.monotonic() + retry_lost
        # one token for the request and its resends: a cancel_requests() that comes while
        # it waits to be sent again (or as its reply stream ends) stops it too
        cancel = _InFlight(key, zenoh.CancellationToken(), threading.Event())
        with self._inflight_lock:
            self._inflight.add(cancel)
        try:
            while True:
                try:
                    yield from self._request_once(key, request, reply_model, timeout, grace,
                                                  one, cancel)
                    return
                except _RouteLost:
                    remaining = give_up - time.monotonic()
                    if remaining <= 0 or self._closing.is_set():
                        raise
                    log.warning("%s: no reply, the route was lost; sending again when a "
                                "server is reachable (%.0f s left)", key, remaining)
                    time.sleep(min(0.2, remaining))  # routes take a moment to update
                    grace = max(0.0, give_up - time.monotonic())
        finally:
            with self._inflight_lock:
                self._inflight.discard(cancel)

    def _request_once(self, key: str, request: BaseModel, reply_model: type[M],
                      timeout: float | None, grace: float, one: bool,
                      cancel: _InFlight) -> Iterator[M]:
        timeout = timeout or self.settings.request_timeout
        cancelled = Cancelled(f"{key}: request cancelled ({self.service} is stopping)")
        if not self._matching(key, grace, cancel):
            if cancel.cancelled.is_set():
                raise cancelled
            raise Unavailable(f"nobody serves {key} (is the service running? "
                              "`steerposer status`)")
        try:
            replies = self.session.get(key, payload=request.model_dump_json().encode(),
                                       target=(zenoh.QueryTarget.BEST_MATCHING if one
                                               else zenoh.QueryTarget.ALL),
                                       consolidation=zenoh.ConsolidationMode.NONE,
                                       timeout=timeout, cancellation_token=cancel.token)
        except Exception:
            if cancel.cancelled.is_set():   # cancelled just before it went out
                raise cancelled from None
            raise
        start = time.monotonic()
        got = 0
        for reply in replies:
            if reply.ok is not None:
                got += 1
                raw = reply.ok.payload.to_bytes()
                try:
                    yield reply_model.model_validate_json(raw)
                except ValidationError as e:
                    raise RequestFailed("bad_reply", describe_validation_error(e)) from None
            else:
                assert reply.err is not None  # a reply is either ok or err
                err = reply.err.payload.to_bytes()
                if b"Timeout" in err[:200] and not err.startswith(b"{"):
                    raise TimeoutError(f"{key} did not answer within {timeout}s")
                raise _decode_error(err)
        if cancel.cancelled.is_set():
            raise cancelled
        if got == 0:
            if time.monotonic() - start >= timeout * 0.9:
                raise TimeoutError(f"{key} did not answer within {timeout}s")
            raise _RouteLost(f"nobody answered on {key}")

    def request(self, key: str, request: BaseModel, reply_model: type[M], *,
                timeout: float | None = None, grace: float = 1.0,
                retry_lost: float = 0.0, one: bool = False) -> M:
        """Send ``request`` and return the first reply (see :meth:`request_stream`)."""
        for item in self.request_stream(key, request, reply_model, timeout=timeout,
                                        grace=grace, retry_lost=retry_lost, one=one):
            return item
        raise Unavailable(f"nobody answered on {key}")  # pragma: no cover

    def cancel_requests(self, prefix: str = "") -> int:
        """Cancel the requests in flight now whose key starts with ``prefix``: each raises
        :class:`Cancelled` at once (requests sent later are not affected). How a stopping
        service stops waiting for a slow peer (a model generating for a minute)."""
        with self._inflight_lock:
            chosen = [c for c in self._inflight if c.key.startswith(prefix)]
        for c in chosen:
            c.cancelled.set()
            c.token.cancel()
        return len(chosen)

    # -- liveliness ----------------------------------------------------------------------
    def declare_alive(self, name: str | None = None) -> None:
        token = self.session.liveliness().declare_token(f"{ALIVE_PREFIX}/{name or self.service}")
        self._tokens.append(token)

    def alive_services(self, timeout: float = 1.0) -> list[str]:
        names = set()
        for reply in self.session.liveliness().get(f"{ALIVE_PREFIX}/**", timeout=timeout):
            if reply.ok is not None:
                names.add(str(reply.ok.key_expr)[len(ALIVE_PREFIX) + 1:])
        # robots' claims are listed by robots(), not as services
        return sorted(n for n in names if not n.startswith("robots/"))

    def _claim_first(self, key: str, settle: float) -> str | None:
        """Hold ``<key>/<claim>`` while this bus is open, unless an earlier claim of ``key``
        exists after ``settle`` (time for tokens to reach the other processes): then the
        token is withdrawn and the earliest claim is returned. A claim names its time and
        this instance, so of two processes claiming at once the later one gives way."""
        claim = f"{time.time_ns():020d}-{self.instance_id}"
        token = self.session.liveliness().declare_token(f"{key}/{claim}")
        time.sleep(settle)
        earlier = []
        for reply in self.session.liveliness().get(f"{key}/*", timeout=max(1.0, settle)):
            if reply.ok is not None:
                held = str(reply.ok.key_expr).rsplit("/", 1)[-1]
                if held < claim:
                    earlier.append(held)
        if earlier:
            token.undeclare()
            return min(earlier)
        self._tokens.append(token)
        return None

    def claim_robot(self, robot_id: str, role: str, settle: float = 0.5) -> None:
        """Hold ``steerposer/alive/robots/<robot_id>/<role>/<claim>`` while this bus is open,
        or raise :class:`Conflict` when an earlier process holds that robot id and role:
        call this before serving the robot's keys, so the earlier process keeps serving."""
        earlier = self._claim_first(f"{ROBOTS_ALIVE}/{robot_id}/{role}", settle)
        if earlier is not None:
            since = int(earlier.split("-", 1)[0]) / 1e9
            holder = earlier.split("-", 1)[1]
            raise Conflict(
                f"robot id {robot_id!r} is taken: a {role} of that id ({holder}) has served "
                f"since {time.strftime('%H:%M:%S', time.localtime(since))}; give this one "
                f"another id (STEERPOSER_ROBOT_ID)")

    def reserve_robot(self, robot_id: str, settle: float = 0.2) -> bool:
        """Hold ``<ROBOTS_RESERVED>/<robot_id>/<claim>`` while this bus is open, unless an
        earlier reservation of that robot exists (then False, and nothing is held): of two
        callers reserving one robot at once, the earlier keeps it."""
        return self._claim_first(f"{ROBOTS_RESERVED}/{robot_id}", settle) is None

    def robot_reservations(self, timeout: float = 1.0) -> dict[str, int]:
        """Robot id -> how many reservations (:meth:`reserve_robot`) are held on it."""
        out: dict[str, int] = {}
        for reply in self.session.liveliness().get(f"{ROBOTS_RESERVED}/**", timeout=timeout):
            if reply.ok is not None:
                robot = str(reply.ok.key_expr)[len(ROBOTS_RESERVED) + 1:].split("/")[0]
                out[robot] = out.get(robot, 0) + 1
        return out

    def robots(self, timeout: float = 1.0) -> dict[str, set[str]]:
        """The robots on the bus: robot id -> the roles alive for it ({"sim", "planner"})."""
        out: dict[str, set[str]] = {}
        for reply in self.session.liveliness().get(f"{ROBOTS_ALIVE}/**", timeout=timeout):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr)[len(ROBOTS_ALIVE) + 1:].split("/")
                if len(parts) >= 2:
                    out.setdefault(parts[0], set()).add(parts[1])
        return dict(sorted(out.items()))

    def is_alive(self, service: str, timeout: float = 1.0) -> bool:
        for reply in self.session.liveliness().get(f"{ALIVE_PREFIX}/{service}",
                                                   timeout=timeout):
            if reply.ok is not None:
                return True
        return False

    def declare_stopping(self) -> None:
        """Say on the bus that this process is stopping, until :meth:`close`: the event log
        and the local router stay up meanwhile (:func:`linger_while_stopping`)."""
        token = self.session.liveliness().declare_token(f"{STOPPING_PREFIX}/{self.instance_id}")
        self._tokens.append(token)

    def linger_while_stopping(self, grace: float = 0.3, limit: float = 15.0) -> list[str]:
        """:func:`linger_while_stopping` for the processes other than this one."""
        return linger_while_stopping(self.session, grace=grace, limit=limit,
                                     exclude=(self.instance_id,))

    def wait_alive(self, service: str, timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.is_alive(service, timeout=0.5):
                return True
            time.sleep(0.1)
        return False

    # -- life cycle ----------------------------------------------------------------------
    def run_forever(self, on_stop: Callable[[], None] | None = None,
                    flush_timeout: float = 10.0) -> None:
        """Block until SIGINT/SIGTERM, then stop in order: declare a stopping token (the
        event log and the router wait for it), ``on_stop()`` (the service finishes or
        cancels its work and publishes what it owes), flush until the event log has
        acknowledged everything (at most ``flush_timeout`` s), close the session."""
        stop = threading.Event()

        def handle(signum, frame):  # noqa: ARG001
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, handle)
        while not stop.wait(0.5):
            pass
        with contextlib.suppress(Exception):  # the session is already gone: nothing to announce
            self.declare_stopping()
        if on_stop:
            on_stop()
        self.close(flush_timeout=flush_timeout)

    def close(self, flush_timeout: float = 0.0) -> bool:
        """Close the session; with ``flush_timeout``, first wait (that long at most, and
        only while the event log is on the bus) for it to acknowledge every published
        event. False: some were not (logged)."""
        if self._closing.is_set():
            return True
        _OPEN_BUSES.discard(self)
        flushed = True
        if flush_timeout and self.durable:
            why = self._flush_while_log_alive(flush_timeout)
            flushed = why is None
            if not flushed:
                log.warning("%s: closing with %d event(s) not acknowledged (%s): they are not "
                            "in the log", self.service, self.pending, why)
        self._closing.set()
        for inbox in self._inboxes:
            inbox.put(None)
        for t in self._threads:
            t.join(timeout=1.0)
        for tok in self._tokens:
            with contextlib.suppress(Exception):
                tok.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()
        return flushed

    def _flush_while_log_alive(self, timeout: float) -> str | None:
        """:meth:`flush`, but give up as soon as no event log is alive to acknowledge.
        None when everything is acknowledged, else why not."""
        deadline = time.monotonic() + timeout
        wait = min(0.1, timeout)  # acknowledgements already on their way
        while not self.flush(wait):
            left = deadline - time.monotonic()
            if left <= 0:
                return f"event_log did not acknowledge them within {timeout:g}s"
            try:
                alive = self.is_alive("event_log", timeout=0.5)
            except Exception:  # the session is gone
                alive = False
            if not alive:
                return None if self.flush(0) else "no event_log is running"
            wait = min(0.5, left)
        return None

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close(flush_timeout=5.0)


def stopping_processes(session: zenoh.Session, timeout: float = 1.0) -> list[str]:
    """Instances (``<service>-<id>``) holding a stopping token (:meth:`Bus.declare_stopping`)."""
    names = set()
    for reply in session.liveliness().get(f"{STOPPING_PREFIX}/**", timeout=timeout):
        if reply.ok is not None:
            names.add(str(reply.ok.key_expr)[len(STOPPING_PREFIX) + 1:])
    return sorted(names)


def linger_while_stopping(session: zenoh.Session, *, grace: float = 0.3, limit: float = 15.0,
                          exclude: Sequence[str] = ()) -> list[str]:
    """Block while other processes on the bus are stopping (at most ``limit`` s), so what
    they publish on the way out still reaches the log: how the event log and the local
    router leave last when Ctrl-C stops them all at once. ``grace``: time for processes
    signalled at the same moment to declare their tokens. Returns who was still stopping
    at the limit (empty: nobody)."""
    time.sleep(grace)
    deadline = time.monotonic() + limit
    while True:
        try:
            names = [n for n in stopping_processes(session, timeout=1.0) if n not in exclude]
        except Exception:  # the session is gone: nobody to wait for
            return []
        if not names or time.monotonic() >= deadline:
            return names
        time.sleep(0.1)


def open_router(settings: CommonSettings | None = None,
                listen: Sequence[str] | None = None,
                peers: Sequence[str] | None = None) -> zenoh.Session:
    """A Zenoh session in router mode: the local stand-in for the eclipse/zenoh router.

    ``peers`` (default ``settings.zenoh_router_peers``): other routers to join as a mesh.
    The router opens even while they are unreachable and keeps trying (Zenoh retries a
    router's connect endpoints, and re-connects a link that drops, every 1-4 s)."""
    settings = settings or CommonSettings()
    endpoints = list(listen) if listen else [settings.zenoh_router]
    connect = list(peers) if peers is not None else list(settings.zenoh_router_peers)
    conf = zenoh_config(settings, mode="router", listen=endpoints, connect=connect,
                        base=router_base_config(settings))
    if connect:
        # Never give up on a peer router, and never refuse to start without it: the
        # other machine may come up later, or the network between them may be down.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return zenoh.open(conf)


def router_base_config(settings: CommonSettings) -> zenoh.Config | None:
    """The router's JSON5 config (authentication, access control), if one is set.

    ``zenoh_credentials_file`` replaces the config's dictionary file, so the same
    ``zenoh/router.json5`` serves compose (``/secrets/...``) and a local router.
    A config that asks for authentication without a readable dictionary is refused
    here: Zenoh would otherwise start a router that nobody can join, or none at all.
    """
    if settings.zenoh_router_config is None:
        return None
    path = Path(settings.zenoh_router_config)
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as e:
        raise ValueError(f"router config {path}: {e}") from None
    if settings.zenoh_credentials_file is not None:
        conf.insert_json5("transport/auth/usrpwd/dictionary_file",
                          json.dumps(str(Path(settings.zenoh_credentials_file).resolve())))
    dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    if dictionary and not Path(dictionary).is_file():
        raise ValueError(f"router config {path} needs the credentials file {dictionary} "
                         "(make one: python -m spine.router --make-credentials DIR)")
    return conf
