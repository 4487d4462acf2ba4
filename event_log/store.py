"""The durable event store: write-ahead log -> Parquet, queried with DuckDB.

Layout under ``<data_dir>/log/``::

    wal/wal-00000042.jsonl                      # "<seq>\\t<event json>" lines, fsynced
    events/date=2026-12-13/type=rating_submitted/part-00000042-1a2b3c4d.parquet
    steerposer.duckdb                           # view `events` over the Parquet files

Guarantees (what the tests in tests/event_log check):

- :meth:`EventStore.append` returns only after the batch is fsynced: an event it reports
  as stored survives ``kill -9``.
- Every ``event_id`` is stored once (retries and duplicates are reported as ``dup``).
- Rolling a WAL segment writes each Parquet file as ``*.tmp``, fsyncs, renames, fsyncs
  the directory, and only then deletes the segment. A crash at any point leaves either
  the WAL line or the Parquet row (or both: recovery skips ids already in Parquet).
  Part names carry a random suffix so re-rolling after a crash never overwrites a file.
- A torn last WAL line (a crash mid-write, never acknowledged) is cut off on recovery.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, date, datetime
from pathlib import Path
from typing import Any, BinaryIO

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.events import ErrorRaised, EventBase, EventError, parse_event
from schemas.log import LogStatus, QueryReply, ReplayChunk, ReplayRequest

log = logging.getLogger("steerposer.event_log")

ARROW_SCHEMA = pa.schema([
    ("seq", pa.int64()),
    ("event_id", pa.string()),
    ("type", pa.string()),
    ("ts", pa.timestamp("us", tz="UTC")),
    ("source", pa.string()),
    ("episode_id", pa.string()),
    ("user_id", pa.string()),
    ("schema_version", pa.int32()),
    ("payload", pa.string()),
])
COLUMNS = [f.name for f in ARROW_SCHEMA]
#: The columns of the view ``events``: the stored ones, then ``date``, the UTC day of
#: ``ts``, which is the file's partition (``date=YYYY-MM-DD``): a filter on it (or on
#: ``type``) reads only the matching files, where a filter on ``ts`` opens every file.
VIEW_COLUMNS = [*COLUMNS, "date"]
#: How DuckDB reads the partitions: hive partitioning with typed columns, so
#: ``date = '2026-12-13'`` and ``type = 'rating_submitted'`` prune files before any is
#: opened (docs/benchmarks.md, "Event log queries"). ``type`` is also in the files; the
#: path's value is the same one (the writer puts each event under its own type).
HIVE_OPTIONS = "hive_partitioning=true, hive_types={'date': DATE, 'type': VARCHAR}"


def parquet_source(glob: str, *, pruned: bool = True) -> str:
    """The SELECT of the view's Parquet part over ``glob``. ``pruned=False`` reads the
    same files without partitioning (what the log did before; the benchmark's baseline),
    deriving ``date`` from ``ts``."""
    stored = ", ".join(COLUMNS)
    if pruned:
        return f"SELECT {stored}, date FROM read_parquet('{glob}', {HIVE_OPTIONS})"
    return (f"SELECT {stored}, CAST(timezone('UTC', ts) AS DATE) AS date "
            f"FROM read_parquet('{glob}', hive_partitioning=false)")
EVENTS_KEY_RE = re.compile(r"^steerposer/events/([a-z_]+)/[^/]+$")
FILES_READ_RE = re.compile(r"Total Files Read: (\d+)")
#: Parquet metadata of a merged file: the names of the files it replaced (JSON list).
COMPACTED_META_KEY = b"steerposer.compacted_from"


class SqlRejected(ValueError):
    """SQL that is not a single read-only query."""


@dataclass
class AppendResult:
    event_id: str | None
    status: str            # "ok" | "dup" | "rejected"
    reason: str | None = None
    event: EventBase | None = None  # the stored event (ok), or the ErrorRaised (rejected)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _row(seq: int, event: EventBase, payload: str) -> dict[str, Any]:
    return {
        "seq": seq,
        "event_id": event.event_id,
        "type": event.type,
        "ts": event.ts,
        "source": event.source,
        "episode_id": getattr(event, "episode_id", None),
        "user_id": getattr(event, "user_id", None),
        "schema_version": event.schema_version,
        "payload": payload,
    }


def error_for(raw: bytes, key_expr: str | None, reason: str,
              code: str = "malformed_event") -> ErrorRaised:
    """The ErrorRaised recorded for a rejected payload.

    Its id is a hash of what was received, so a producer re-sending the same bad
    payload records one error, not one per retry.
    """
    digest = hashlib.sha256((key_expr or "").encode() + b"\0" + raw).hexdigest()[:32]
    offending = None
    try:
        body = json.loads(raw)
        if isinstance(body, dict) and isinstance(body.get("event_id"), str):
            offending = body["event_id"][:64]
    except Exception:
        pass
    return ErrorRaised(
        event_id="err" + digest, source="event_log", code=code, message=reason[:4000],
        key_expr=(key_expr or None) and key_expr[:1024], offending_event_id=offending,
        payload_excerpt=raw[:300].decode("utf-8", "replace"),
    )


class EventStore:
    """The event log's storage. One writer (the caller of :meth:`append`), many readers."""

    def __init__(self, root: Path, *, roll_events: int = 50_000, roll_seconds: float = 5.0,
                 fsync: bool = True, query_memory_mb: int = 1024, query_threads: int = 2):
        self.root = Path(root)
        self.wal_dir = self.root / "log" / "wal"
        self.events_dir = self.root / "log" / "events"
        self.duckdb_path = self.root / "log" / "steerposer.duckdb"
        self.roll_events = roll_events
        self.roll_seconds = roll_seconds
        self.fsync = fsync
        self.wal_dir.mkdir(parents=True, exist_ok=True)
        self.events_dir.mkdir(parents=True, exist_ok=True)

        self._lock = threading.RLock()      # guards tail, ids, files, duckdb
        self._ids: set[str] = set()
        self._tail: list[dict[str, Any]] = []
        self._tail_segments: list[int] = []  # segment of each tail row
        self._tail_table: pa.Table | None = None
        self._seq = 0
        self._segment = 0
        self._segment_opened = time.monotonic()
        self._wal_file: BinaryIO | None = None
        self._parquet_files = 0
        self.rejected = 0
        self.duplicates = 0  # retries and re-sends that were already stored

        self._recover()
        self._open_segment(self._segment + 1)
        self._query_con = duckdb.connect()  # in memory: `events` = Parquet + tail
        # DuckDB spills big sorts and joins to its temp directory, which it also adds to
        # allowed_directories: keep it inside the log (by default it is ./.tmp of
        # whatever the working directory is). And bound what one query can take, so a
        # hostile query fails instead of taking the log's process down.
        spill = self.root / "log" / "duckdb_tmp"
        self._query_con.execute(f"SET temp_directory='{spill}'")
        self._query_con.execute(f"SET memory_limit='{int(query_memory_mb)}MB'")
        self._query_con.execute(f"SET max_temp_directory_size='{int(query_memory_mb)}MB'")
        self._query_con.execute(f"SET threads={int(query_threads)}")
        self._query_con.execute(f"SET allowed_directories=['{self.events_dir}/']")
        self._query_con.execute("SET enable_external_access=false")
        self._query_con.execute("SET lock_configuration=true")
        self._refresh_views()

    # -- recovery ------------------------------------------------------------------
    def _recover(self) -> None:
        for stale in self.events_dir.rglob("*.tmp"):
            stale.unlink()  # half-written by a crash; its events are in the WAL or parts
        self._finish_compactions()
        files = sorted(self.events_dir.rglob("*.parquet"))
        for f in files:
            t = pq.read_table(f, columns=["seq", "event_id"])
            self._ids.update(t.column("event_id").to_pylist())
            if t.num_rows:
                self._seq = max(self._seq, max(t.column("seq").to_pylist()))
        self._parquet_files = len(files)
        for seg_path in sorted(self.wal_dir.glob("wal-*.jsonl")):
            segno = int(seg_path.stem.split("-")[1])
            self._segment = max(self._segment, segno)
            good = 0
            with open(seg_path, "rb") as fh:
                data = fh.read()
            for line in data.split(b"\n"):
                if not line:
                    continue
                if not data[good:].startswith(line + b"\n"):
                    break  # torn last line: never fsynced, never acknowledged
                try:
                    seq_s, payload = line.split(b"\t", 1)
                    event = parse_event(payload)
                    seq = int(seq_s)
                except (ValueError, EventError):
                    break
                good += len(line) + 1
                self._seq = max(self._seq, seq)
                if event.event_id in self._ids:
                    continue
                self._ids.add(event.event_id)
                self._tail.append(_row(seq, event, payload.decode()))
                self._tail_segments.append(segno)
            if good < len(data):
                log.warning("cutting torn tail of %s (%d bytes)", seg_path, len(data) - good)
                with open(seg_path, "r+b") as fh:
                    fh.truncate(good)
                    os.fsync(fh.fileno())
        self._tail_table = None

    def _open_segment(self, segno: int) -> None:
        if self._wal_file is not None:
            self._wal_file.close()
        self._segment = segno
        self._segment_count = 0  # events appended to this segment
        # the open segment, appended to until it rolls (closed above, or by close())
        self._wal_file = open(self.wal_dir / f"wal-{segno:08d}.jsonl", "ab")  # noqa: SIM115
        if self.fsync:
            _fsync_dir(self.wal_dir)
        self._segment_opened = time.monotonic()

    # -- appending -------------------------------------------------------------------
    def append(self, items: list[tuple[bytes, str | None]]) -> list[AppendResult]:
        """Validate, dedup and durably store a batch of (payload, key_expr) pairs.

        Returns one result per item, after a single fsync for the whole batch.
        """
        results: list[AppendResult] = []
        lines: list[bytes] = []
        rows: list[dict[str, Any]] = []
        with self._lock:
            batch_ids: set[str] = set()
            for raw, key in items:
                try:
                    event = parse_event(raw)
                    if key is not None:
                        m = EVENTS_KEY_RE.match(key)
                        if not m:
                            raise EventError(f"key expression {key!r} is not "
                                             "steerposer/events/<type>/<key>")
                        if m.group(1) != event.type:
                            raise EventError(f"key says type {m.group(1)!r}, "
                                             f"payload says {event.type!r}")
                except EventError as e:
                    err = error_for(raw, key, str(e))
                    self.rejected += 1
                    results.append(AppendResult(err.offending_event_id, "rejected",
                                                str(e), err))
                    event = err  # the error event itself is stored
                    if event.event_id in self._ids or event.event_id in batch_ids:
                        continue
                else:
                    if event.event_id in self._ids or event.event_id in batch_ids:
                        results.append(AppendResult(event.event_id, "dup"))
                        self.duplicates += 1
                        continue
                    results.append(AppendResult(event.event_id, "ok", event=event))
                batch_ids.add(event.event_id)
                self._seq += 1
                # what a Bus producer sent is already the canonical one-line JSON
                payload = (raw.decode() if event.type != "error_raised" and b"\n" not in raw
                           and raw.startswith(b'{"event_id"') else event.model_dump_json())
                lines.append(f"{self._seq}\t{payload}\n".encode())
                rows.append(_row(self._seq, event, payload))
            if lines:
                wal = self._wal_file
                assert wal is not None, "a segment is open from __init__ on"
                wal.write(b"".join(lines))
                wal.flush()
                if self.fsync:
                    os.fsync(wal.fileno())
                self._ids.update(batch_ids)
                self._tail.extend(rows)
                self._tail_segments.extend([self._segment] * len(rows))
                self._segment_count += len(rows)
                self._tail_table = None
        return results

    # -- rolling WAL -> Parquet --------------------------------------------------------
    def roll_due(self) -> bool:
        with self._lock:
            age = time.monotonic() - self._segment_opened
            return bool(self._tail) and (self._segment_count >= self.roll_events
                                         or age >= self.roll_seconds)

    def roll(self) -> int:
        """Move every closed WAL segment's events into Parquet. Returns rows written."""
        with self._lock:
            if not self._tail:
                return 0
            # Every tail row belongs to a segment older than the one opened here (the
            # writer appends only under this lock), so the whole tail rolls.
            last = self._segment
            self._open_segment(self._segment + 1)
            written = self._write_parquet(self._tail, last)
            self._tail, self._tail_segments = [], []
            self._tail_table = None
            # every closed segment is now in Parquet (or held only duplicates)
            for p in self.wal_dir.glob("wal-*.jsonl"):
                if int(p.stem.split("-")[1]) < self._segment:
                    p.unlink()
            if self.fsync:
                _fsync_dir(self.wal_dir)
            self._refresh_views()
            return written

    def _write_parquet(self, rows: list[dict[str, Any]], segno: int) -> int:
        if not rows:
            return 0
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in rows:
            groups.setdefault((_partition_day(r["ts"]).isoformat(), r["type"]), []).append(r)
        suffix = uuid.uuid4().hex[:8]
        touched = set()
        for (day, etype), grp in groups.items():
            part_dir = self.events_dir / f"date={day}" / f"type={etype}"
            part_dir.mkdir(parents=True, exist_ok=True)
            final = part_dir / f"part-{segno:08d}-{suffix}.parquet"
            tmp = final.with_suffix(".parquet.tmp")
            table = pa.Table.from_pylist(grp, schema=ARROW_SCHEMA)
            with open(tmp, "wb") as fh:
                pq.write_table(table, fh, compression="zstd")
                fh.flush()
                if self.fsync:
                    os.fsync(fh.fileno())
            os.replace(tmp, final)
            touched.add(part_dir)
            self._parquet_files += 1
        if self.fsync:
            for d in touched:
                _fsync_dir(d)
        return len(rows)

    # -- compaction: many small part files -> one per partition ------------------------
    def partitions_to_compact(self, min_files: int) -> list[tuple[Path, int]]:
        """Partition directories holding at least ``min_files`` Parquet files, the most
        files first. Every roll adds one small file to each (day, type) it touched, so a
        busy day ends with thousands per type (docs/benchmarks.md, "Event log queries")."""
        counts = [(d, sum(1 for _ in d.glob("*.parquet")))
                  for d in self.events_dir.glob("date=*/type=*") if d.is_dir()]
        return sorted(((d, n) for d, n in counts if n >= max(2, min_files)),
                      key=lambda x: -x[1])

    def compact(self, part_dir: Path) -> int:
        """Merge the Parquet files of one partition into one file (rows in ``seq``
        order). Returns how many files it replaced.

        The merge reads and writes outside the lock (files are never modified once
        written; rolls only add new ones, which this leaves alone), then, under it, the
        merged file is renamed into place and its sources deleted: a query sees either
        the sources or the merged file, never both. The merged file names its sources in
        its metadata, so a crash between rename and deletion is finished on recovery
        (:meth:`_finish_compactions`) instead of leaving every event twice.
        """
        sources = sorted(part_dir.glob("*.parquet"))
        if len(sources) < 2:
            return 0
        # ParquetFile: the file's own columns (read_table would add the path's as well)
        table = pa.concat_tables([pq.ParquetFile(f).read() for f in sources])
        table = table.sort_by("seq")
        meta = {COMPACTED_META_KEY: json.dumps([f.name for f in sources]).encode()}
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
        final = part_dir / f"compacted-{uuid.uuid4().hex[:12]}.parquet"
        tmp = final.with_suffix(".parquet.tmp")
        with open(tmp, "wb") as fh:
            pq.write_table(table, fh, compression="zstd")
            fh.flush()
            if self.fsync:
                os.fsync(fh.fileno())
        with self._lock:
            os.replace(tmp, final)
            if self.fsync:
                _fsync_dir(part_dir)
            for f in sources:
                f.unlink()
            if self.fsync:
                _fsync_dir(part_dir)
            self._parquet_files -= len(sources) - 1
            self._refresh_views()
        return len(sources)

    def _finish_compactions(self) -> None:
        """Delete the sources of merged files that a crash left behind them."""
        for merged in list(self.events_dir.rglob("compacted-*.parquet")):
            if not merged.exists():  # an older merge, itself replaced by a newer one
                continue
            meta = pq.read_schema(merged).metadata or {}
            for name in json.loads(meta.get(COMPACTED_META_KEY, b"[]")):
                leftover = merged.parent / name
                if leftover.exists() and leftover != merged:
                    log.warning("removing %s: already merged into %s", leftover, merged.name)
                    leftover.unlink()

    def close(self) -> None:
        with self._lock:
            if self._wal_file is not None:
                self._wal_file.close()
                self._wal_file = None
            self._query_con.close()

    # -- reading -------------------------------------------------------------------------
    def _parquet_glob(self) -> str:
        return f"{self.events_dir}/**/*.parquet"

    def _refresh_views(self) -> None:
        """Point `events` at the current Parquet files (+ the tail, in memory)."""
        with self._lock:
            has_files = self._parquet_files > 0
            parts = []
            if has_files:
                parts.append(parquet_source(self._parquet_glob()))
            parts.append(f"SELECT {', '.join(VIEW_COLUMNS)} FROM events_tail")
            self._query_con.register("events_tail", self._tail_arrow())
            self._query_con.execute("CREATE OR REPLACE TEMP VIEW events AS " +
                                    " UNION ALL ".join(parts))
            self._update_duckdb_file(has_files)

    def _update_duckdb_file(self, has_files: bool) -> None:
        # The file lets people query the log with any DuckDB client while the
        # service is down. Only this process opens it read-write, and only briefly.
        if not has_files:
            return
        try:
            con = duckdb.connect(str(self.duckdb_path))
            con.execute("CREATE OR REPLACE VIEW events AS " +
                        parquet_source(self._parquet_glob()))
            con.close()
        except duckdb.Error as e:  # someone holds it open: the live view still works
            log.warning("could not update %s: %s", self.duckdb_path, e)

    def _tail_arrow(self) -> pa.Table:
        if self._tail_table is None:
            table = pa.Table.from_pylist(self._tail, schema=ARROW_SCHEMA)
            # the day each row's Parquet file will be under (_write_parquet's partition)
            days = pa.array([_partition_day(r["ts"]) for r in self._tail], pa.date32())
            self._tail_table = table.append_column("date", days)
        return self._tail_table

    @staticmethod
    def check_read_only(sql: str) -> None:
        try:
            statements = duckdb.extract_statements(sql)
        except duckdb.Error as e:
            raise SqlRejected(f"SQL does not parse: {e}") from None
        if len(statements) != 1:
            raise SqlRejected(f"one statement at a time, got {len(statements)}")
        kind = statements[0].type
        if kind != duckdb.StatementType.SELECT:
            raise SqlRejected(f"only read queries (SELECT/WITH) are allowed, got "
                              f"{kind.name}")

    def query(self, sql: str, max_rows: int = 10_000, timeout: float = 30.0) -> QueryReply:
        self.check_read_only(sql)
        start = time.perf_counter()
        # Temp views and registered tables are per connection, so queries share one
        # connection, one at a time; a timer interrupts a query that runs too long.
        with self._lock:
            con = self._query_con
            con.register("events_tail", self._tail_arrow())
            timer = threading.Timer(timeout, con.interrupt)
            timer.start()
            try:
                rel = con.execute(sql)
                columns = [d[0] for d in rel.description] if rel.description else []
                types = [str(d[1]) for d in rel.description] if rel.description else []
                rows = rel.fetchmany(max_rows + 1)
            except duckdb.InterruptException:
                raise SqlRejected(f"query interrupted after {timeout}s") from None
            except duckdb.Error as e:
                raise SqlRejected(f"{type(e).__name__}: {e}") from None
            finally:
                timer.cancel()
                # A result with more rows than fetched stays open on the connection, and
                # DuckDB then refuses every later statement on it (every query and replay
                # of the log would fail from then on): drop the rest.
                with contextlib.suppress(duckdb.Error):
                    con.abort()
        truncated = len(rows) > max_rows
        rows = rows[:max_rows]
        return QueryReply(columns=columns, types=types,
                          rows=[[_jsonable(v) for v in r] for r in rows],
                          truncated=truncated, seconds=time.perf_counter() - start)

    def files_read(self, sql: str) -> int:
        """How many Parquet files DuckDB opens to answer ``sql`` (EXPLAIN ANALYZE runs
        it): what partition pruning saves, for tests and the benchmark."""
        self.check_read_only(sql)
        with self._lock:
            self._query_con.register("events_tail", self._tail_arrow())
            plan = "\n".join(r[1] for r in self._query_con.execute("EXPLAIN ANALYZE " + sql)
                             .fetchall())
        return sum(int(n) for n in FILES_READ_RE.findall(plan))

    def replay(self, req: ReplayRequest) -> Iterator[ReplayChunk]:
        where: list[str] = []
        params: list[Any] = []
        if req.types:
            where.append("type IN (" + ", ".join("?" for _ in req.types) + ")")
            params.extend(req.types)
        for col, val in (("user_id", req.user_id), ("episode_id", req.episode_id)):
            if val is not None:
                where.append(f"{col} = ?")
                params.append(val)
        # A time window also filters on the day partition, so a replay of the last hour
        # opens only today's files (a filter on ts alone opens every file).
        if req.since is not None:
            where.append("ts >= ? AND date >= ?")
            params.extend([req.since, _partition_day(req.since)])
        if req.until is not None:
            where.append("ts < ? AND date <= ?")
            params.extend([req.until, _partition_day(req.until)])
        if req.after_seq is not None:
            where.append("seq > ?")
            params.append(req.after_seq)
        sql = "SELECT seq, payload FROM events"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY seq"
        if req.limit:
            sql += f" LIMIT {int(req.limit)}"
        with self._lock:  # read it all at once: the connection is shared
            self._query_con.register("events_tail", self._tail_arrow())
            rows = self._query_con.execute(sql, params).fetchall()
        for i in range(0, len(rows), req.chunk):
            part = rows[i:i + req.chunk]
            yield ReplayChunk(events=[r[1] for r in part], first_seq=part[0][0],
                              last_seq=part[-1][0], done=i + req.chunk >= len(rows))
        if not rows:
            yield ReplayChunk(events=[], done=True)

    def status(self) -> LogStatus:
        with self._lock:
            return LogStatus(events=len(self._ids), wal_events=len(self._tail),
                             parquet_files=self._parquet_files, last_seq=self._seq,
                             rejected=self.rejected, duplicates=self.duplicates,
                             data_dir=str(self.root),
                             duckdb_file=str(self.duckdb_path))

    def __contains__(self, event_id: str) -> bool:
        with self._lock:
            return event_id in self._ids


def _partition_day(ts: datetime) -> date:
    """The UTC day of a timestamp: its event's partition (``date=YYYY-MM-DD``)."""
    return (ts.astimezone(UTC) if ts.tzinfo else ts).date()


def _jsonable(v: Any) -> Any:
    if isinstance(v, datetime):
        return v.astimezone(UTC).isoformat() if v.tzinfo else v.isoformat()
    if isinstance(v, date):  # the view's `date` column
        return v.isoformat()
    if isinstance(v, (bytes, bytearray)):
        return v.decode("utf-8", "replace")
    if isinstance(v, (int, float, str, bool)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return str(v)
