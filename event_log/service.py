"""The event log service: subscribe to every event, store it durably, acknowledge it.

One loop (the writer thread) owns the store's write side:

    samples --(Zenoh thread: enqueue only)--> inbox
    writer: take a batch -> EventStore.append (one fsync) -> ack each producer
            -> announce ErrorRaised for rejected payloads -> roll WAL to Parquet when due

Queries and replays are answered from other threads on the store's read side.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from event_log.settings import EventLogSettings
from event_log.store import EventStore, SqlRejected
from schemas.log import (
    QUERY_KEY,
    REPLAY_KEY,
    STATUS_KEY,
    LogStatus,
    QueryReply,
    QueryRequest,
    ReplayRequest,
    StatusRequest,
)
from spine.bus import Bus
from spine.errors import ServiceError
from spine.settings import CommonSettings, settings_or_exit

log = logging.getLogger("steerposer.event_log")


class EventLogService:
    def __init__(self, settings: EventLogSettings | None = None, bus: Bus | None = None):
        self.settings = settings or EventLogSettings.load()
        self.store = EventStore(self.settings.data_dir, roll_events=self.settings.roll_events,
                                roll_seconds=self.settings.roll_seconds,
                                fsync=self.settings.fsync,
                                query_memory_mb=self.settings.query_memory_mb,
                                query_threads=self.settings.query_threads)
        self.bus = bus or Bus.open("event_log", self.settings, durable=False)
        self._inbox: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._writer = threading.Thread(target=self._write_loop, name="event_log-writer",
                                        daemon=True)
        self._compactor = threading.Thread(target=self._compact_loop,
                                           name="event_log-compactor", daemon=True)

    # -- wiring ---------------------------------------------------------------------
    def start(self) -> EventLogService:
        self._writer.start()
        if self.settings.compact_min_files:
            self._compactor.start()
        self.bus.subscribe_raw_events(lambda p, k, a: self._inbox.put((p, k, a)))
        self.bus.serve(QUERY_KEY, QueryRequest, self._query)
        self.bus.serve(REPLAY_KEY, ReplayRequest, self._replay, stream=True)
        self.bus.serve(STATUS_KEY, StatusRequest, self._status)
        self.bus.declare_alive()
        log.info("event_log: %s", self.store.status())
        return self

    def stop(self) -> None:
        self._stop.set()
        self._writer.join(timeout=10)
        if self._compactor.is_alive():
            self._compactor.join(timeout=30)
        self.bus.close()
        self.store.close()

    # -- the write loop ------------------------------------------------------------
    def _take_batch(self) -> list[tuple[bytes, str, str | None]]:
        try:
            first = self._inbox.get(timeout=0.1)
        except queue.Empty:
            return []
        batch = [first]
        deadline = time.monotonic() + self.settings.batch_wait_ms / 1000.0
        while len(batch) < self.settings.batch_max:
            try:
                batch.append(self._inbox.get_nowait())
            except queue.Empty:
                if time.monotonic() >= deadline:
                    break
                time.sleep(0.0002)
        return batch

    def _write_loop(self) -> None:
        while not self._stop.is_set() or not self._inbox.empty():
            batch = self._take_batch()
            if batch:
                try:
                    self._write(batch)
                except Exception:  # disk full, ...: nothing was acked; producers retry
                    log.exception("event_log: batch of %d not stored", len(batch))
                    time.sleep(0.5)
            try:
                if self.store.roll_due():
                    self.store.roll()
            except Exception:
                log.exception("event_log: roll failed (events stay in the WAL)")

    def _compact_loop(self) -> None:
        # Its own thread: a merge reads and writes a partition outside the store's lock,
        # so appends (and acknowledgements) go on meanwhile.
        while not self._stop.wait(self.settings.compact_interval):
            try:
                for part, n in self.store.partitions_to_compact(self.settings.compact_min_files):
                    if self._stop.is_set():
                        break
                    started = time.monotonic()
                    self.store.compact(part)
                    log.info("event_log: merged %d files of %s in %.2fs", n,
                             part.relative_to(self.store.events_dir),
                             time.monotonic() - started)
            except Exception:  # disk full, ...: the small files stay, and still answer
                log.exception("event_log: compaction failed")

    def _write(self, batch: list[tuple[bytes, str, str | None]]) -> None:
        results = self.store.append([(p, k) for p, k, _ in batch])
        acks: dict[str, tuple[list[str], dict[str, str]]] = {}
        for (_, _, ack_key), res in zip(batch, results):
            if res.status == "rejected":
                if res.event is not None:
                    self._announce(res.event)
                if ack_key and res.event_id:
                    acks.setdefault(ack_key, ([], {}))[1][res.event_id] = res.reason or ""
            elif ack_key and res.event_id:
                acks.setdefault(ack_key, ([], {}))[0].append(res.event_id)
        for ack_key, (ok, rejected) in acks.items():
            try:
                self.bus.send_ack(ack_key, ok, rejected)
            except Exception:  # the producer retries and gets a dup-ack later
                log.warning("event_log: ack to %s failed", ack_key)

    def _announce(self, event) -> None:
        try:
            self.bus.announce(event)
        except Exception:
            log.warning("event_log: could not announce %s", event.event_id)

    # -- queryables ----------------------------------------------------------------
    def _query(self, req: QueryRequest) -> QueryReply:
        try:
            return self.store.query(req.sql, req.max_rows, timeout=self.settings.query_timeout)
        except SqlRejected as e:
            raise ServiceError("bad_sql", str(e)) from None

    def _replay(self, req: ReplayRequest):
        try:
            yield from self.store.replay(req)
        except Exception as e:
            raise ServiceError("bad_replay", str(e)) from None

    def _status(self, _req: StatusRequest) -> LogStatus:
        return self.store.status()


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    settings_or_exit("event_log", CommonSettings)
    settings_or_exit("event_log", EventLogSettings)
    service = EventLogService(EventLogSettings.load()).start()
    print(f"event_log: storing under {service.store.root / 'log'}; "
          f"{service.store.status().events} events", flush=True)
    stop = threading.Event()
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.5):
        pass
    # Last to leave: Ctrl-C stops every service at once, and what they publish while
    # stopping must still be stored and acknowledged. (The local router waits for us.)
    bus = service.bus
    try:
        bus.declare_stopping()
        left = bus.linger_while_stopping(grace=service.settings.stop_grace_seconds,
                                         limit=service.settings.stop_wait_seconds)
        if left:
            log.warning("event_log: stopping although %s still are", ", ".join(left))
    except Exception:  # the router is gone: nobody can reach us anyway
        pass
    service.stop()
    return 0
