"""The event log as history grows: queries over 10 million events, with partition
pruning on and off, and the cost of many small part files (issue 17, item 4).

    flock /tmp/heavy.lock .venv/bin/python bench/bench_log.py [--events 10000000]
        [--days 30] [--users 2000] [--dir DIR] [--keep] [--json FILE]

Writes the events' Parquet directly with pyarrow, in the log's own layout
(``events/date=YYYY-MM-DD/type=<type>/*.parquet``, the store's schema, zstd), one file
per (day, type) as compaction leaves them. Then times each query over the view as the
store defines it (``event_log.store.parquet_source``: hive partitioning, typed columns)
against the same files read without partitioning (how the log read them before), on
connections configured like the log's query connection (memory limit, threads, no
external access, only the events directory readable). Prints per query the median of
``--repeat`` runs, the files DuckDB opened (EXPLAIN ANALYZE) and the ratio off / on.

Second part: one day's events as the log rolls them (one small file per type per roll)
against the same rows merged (``EventStore.compact``): query time, files, and what the
merge costs.
"""
from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from datetime import UTC, date, datetime, timedelta
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from event_log.store import (  # noqa: E402
    ARROW_SCHEMA,
    FILES_READ_RE,
    EventStore,
    parquet_source,
)

#: Event types and their share of a fleet's history (an episode writes a task, a few
#: LMP calls, a trajectory, an outcome and its close; some are rated).
TYPES = {
    "lmp_code_generated": 0.30, "trajectory_planned": 0.12, "outcome_recorded": 0.12,
    "task_requested": 0.12, "episode_closed": 0.12, "decision_curve_computed": 0.08,
    "rating_submitted": 0.06, "projections_computed": 0.04, "alpha_updated": 0.02,
    "error_raised": 0.01, "reference_curve_computed": 0.005, "steering_vector_trained": 0.005,
}
START = date(2026, 11, 1)


def day_table(day: date, n: int, first_seq: int, users: int, rng: np.random.Generator,
              ) -> pa.Table:
    """``n`` events of one day in seq order, with the store's columns."""
    names = list(TYPES)
    types = rng.choice(len(names), size=n, p=np.array(list(TYPES.values())) / sum(TYPES.values()))
    seq = np.arange(first_seq, first_seq + n, dtype=np.int64)
    midnight = int(datetime(day.year, day.month, day.day, tzinfo=UTC).timestamp() * 1e6)
    ts = midnight + np.sort(rng.integers(0, 86_400 * 10**6, size=n))
    user = rng.integers(0, users, size=n)
    seq_s = pc.cast(pa.array(seq), pa.string())
    user_s = pc.binary_join_element_wise("u", pc.utf8_lpad(pc.cast(pa.array(user), pa.string()),
                                                          5, "0"), "")
    type_s = pa.array(np.array(names, dtype=object)[types], pa.string())
    event_id = pc.binary_join_element_wise("e", pc.utf8_lpad(seq_s, 31, "0"), "")
    episode = pc.binary_join_element_wise(
        "ep-", pc.cast(pa.array(seq // 8), pa.string()), "")
    # a payload of the usual size (~200 bytes): the event's JSON
    payload = pc.binary_join_element_wise(
        '{"event_id":"', event_id, '","type":"', type_s, '","user_id":"', user_s,
        '","episode_id":"', episode, '","chosen_object":"apple","alpha":{"healthiness":',
        pc.cast(pa.array(user % 7 - 3), pa.string()), '},"query":"grab me a snack"}', "")
    return pa.table({
        "seq": seq, "event_id": event_id, "type": type_s,
        "ts": pa.array(ts, pa.timestamp("us", tz="UTC")), "source": pa.array(
            np.array(["planner", "sim", "calibrator", "cli"], dtype=object)[types % 4],
            pa.string()),
        "episode_id": episode, "user_id": user_s,
        "schema_version": pa.array(np.ones(n, dtype=np.int32)), "payload": payload,
    }, schema=ARROW_SCHEMA)


def write_partitions(events_dir: Path, table: pa.Table, day: date, parts: int = 1,
                     rng: np.random.Generator | None = None) -> int:
    """Write ``table`` (one day) as the log does: per type, ``parts`` files each (rows
    cut in seq order, as successive rolls would). Returns files written."""
    written = 0
    for etype in TYPES:
        rows = table.filter(pc.equal(table["type"], etype))
        if not rows.num_rows:
            continue
        d = events_dir / f"date={day.isoformat()}" / f"type={etype}"
        d.mkdir(parents=True, exist_ok=True)
        bounds = np.linspace(0, rows.num_rows, min(parts, rows.num_rows) + 1).astype(int)
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            pq.write_table(rows.slice(a, b - a), d / f"part-{i:08d}-bench.parquet",
                           compression="zstd")
            written += 1
    return written


def connect(events_dir: Path, pruned: bool, threads: int, memory_mb: int
            ) -> duckdb.DuckDBPyConnection:
    """A connection like the log's query connection, with view ``events``."""
    con = duckdb.connect()
    con.execute(f"SET memory_limit='{memory_mb}MB'")
    con.execute(f"SET threads={threads}")
    con.execute(f"CREATE VIEW events AS {parquet_source(f'{events_dir}/**/*.parquet', pruned=pruned)}")
    con.execute(f"SET allowed_directories=['{events_dir}/']")
    con.execute("SET enable_external_access=false")
    con.execute("SET lock_configuration=true")
    return con


def files_read(con: duckdb.DuckDBPyConnection, sql: str) -> int:
    plan = "\n".join(r[1] for r in con.execute("EXPLAIN ANALYZE " + sql).fetchall())
    return sum(int(n) for n in FILES_READ_RE.findall(plan))


def timed(con: duckdb.DuckDBPyConnection, sql: str, repeat: int) -> tuple[float, list]:
    rows: list = []
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        rows = con.execute(sql).fetchall()
        times.append(time.perf_counter() - t)
    return statistics.median(times), rows


def queries(last: date, user: str) -> dict[str, str]:
    week = (last - timedelta(days=6)).isoformat()
    return {
        "group-by type, all history": "select type, count(*) from events group by 1 order by 1",
        "group-by type, one day": f"select type, count(*) from events where date = "
                                  f"'{last.isoformat()}' group by 1 order by 1",
        "closed episodes per day, last 7 days": "select date, count(*) from events where "
                                                f"type = 'episode_closed' and date >= '{week}' "
                                                "group by 1 order by 1",
        "per-user history, all": f"select seq, type, ts from events where user_id = '{user}' "
                                 "order by seq",
        "per-user ratings, all": f"select seq, ts, payload from events where user_id = '{user}' "
                                 "and type = 'rating_submitted' order by seq",
        "per-user history, last 7 days": f"select seq, type, ts from events where user_id = "
                                         f"'{user}' and date >= '{week}' order by seq",
    }


def bench_pruning(events_dir: Path, args, last: date) -> list[dict]:
    on = connect(events_dir, True, args.threads, args.memory_mb)
    off = connect(events_dir, False, args.threads, args.memory_mb)
    out = []
    for name, sql in queries(last, "u00042").items():
        t_off, rows_off = timed(off, sql, args.repeat)
        t_on, rows_on = timed(on, sql, args.repeat)
        assert rows_on == rows_off, f"{name}: pruning changed the answer"
        out.append({"query": name, "sql": sql, "rows": len(rows_on),
                    "seconds_off": t_off, "seconds_on": t_on, "ratio_off_on": t_off / t_on,
                    "files_off": files_read(off, sql), "files_on": files_read(on, sql)})
    return out


def bench_small_files(root: Path, args, rng: np.random.Generator) -> dict:
    """One day as rolled (``--rolls`` small files per type) vs the same rows merged."""
    store_root = root / "small"
    events_dir = store_root / "log" / "events"
    day = START
    table = day_table(day, args.events // args.days, 1, args.users, rng)
    n_files = write_partitions(events_dir, table, day, parts=args.rolls)
    sqls = {k: v for k, v in queries(day, "u00042").items() if "7 days" not in k}
    con = connect(events_dir, True, args.threads, args.memory_mb)
    rolled = {k: timed(con, q, args.repeat)[0] for k, q in sqls.items()}
    con.close()
    store = EventStore(store_root, fsync=True)
    started = time.perf_counter()
    merged_files = sum(store.compact(p) for p, _ in store.partitions_to_compact(2))
    merge_s = time.perf_counter() - started
    store.close()
    con = connect(events_dir, True, args.threads, args.memory_mb)
    merged = {k: timed(con, q, args.repeat)[0] for k, q in sqls.items()}
    files_after = sum(1 for _ in events_dir.rglob("*.parquet"))
    return {"events": table.num_rows, "files_rolled": n_files, "files_merged": files_after,
            "merged_sources": merged_files, "merge_seconds": merge_s,
            "queries": [{"query": k, "seconds_rolled": rolled[k], "seconds_merged": merged[k],
                         "ratio_rolled_merged": rolled[k] / merged[k]} for k in sqls]}


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bench_startup(root: Path) -> dict:
    """What a restart of the log costs over this history: recovery reads the ids."""
    before = _rss_mb()
    started = time.perf_counter()
    store = EventStore(root, fsync=False)
    seconds = time.perf_counter() - started
    out = {"seconds": seconds, "rss_mb": _rss_mb() - before, "events": store.status().events}
    store.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--events", type=int, default=10_000_000)
    ap.add_argument("--days", type=int, default=30)
    ap.add_argument("--users", type=int, default=2000)
    ap.add_argument("--rolls", type=int, default=200,
                    help="small files per type for the one-day small-files part")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="the log's query_threads")
    ap.add_argument("--memory-mb", type=int, default=1024, help="the log's query_memory_mb")
    ap.add_argument("--dir", type=Path, help="where to write (default: a temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the generated files")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    root = args.dir or Path(tempfile.mkdtemp(prefix="bench_log-"))
    events_dir = root / "log" / "events"
    rng = np.random.default_rng(0)
    try:
        started = time.perf_counter()
        per_day = args.events // args.days
        files = 0
        for i in range(args.days):
            day = START + timedelta(days=i)
            files += write_partitions(events_dir, day_table(day, per_day, 1 + i * per_day,
                                                            args.users, rng), day)
        gen_s = time.perf_counter() - started
        size = sum(f.stat().st_size for f in events_dir.rglob("*.parquet"))
        last = START + timedelta(days=args.days - 1)
        print(f"{per_day * args.days:,} events, {args.days} days x {len(TYPES)} types: "
              f"{files} files, {size / 1e6:.0f} MB, written in {gen_s:.1f} s")
        pruning = bench_pruning(events_dir, args, last)
        print(f"\n{'query':40s} {'rows':>7s} {'off s':>8s} {'on s':>8s} {'off/on':>7s} "
              f"{'files off':>9s} {'files on':>8s}")
        for r in pruning:
            print(f"{r['query']:40s} {r['rows']:7d} {r['seconds_off']:8.3f} "
                  f"{r['seconds_on']:8.3f} {r['ratio_off_on']:6.1f}x {r['files_off']:9d} "
                  f"{r['files_on']:8d}")
        startup = bench_startup(root)
        print(f"\nEventStore start over them (loads every event id, for dedup): "
              f"{startup['seconds']:.1f} s, +{startup['rss_mb']:.0f} MB resident")
        small = bench_small_files(root, args, rng)
        print(f"\none day, {small['events']:,} events: {small['files_rolled']} files as rolled "
              f"({args.rolls} per type) vs {small['files_merged']} merged "
              f"(merge: {small['merge_seconds']:.2f} s)")
        print(f"{'query':40s} {'rolled s':>9s} {'merged s':>9s} {'ratio':>7s}")
        for r in small["queries"]:
            print(f"{r['query']:40s} {r['seconds_rolled']:9.3f} {r['seconds_merged']:9.3f} "
                  f"{r['ratio_rolled_merged']:6.1f}x")
        if args.json:
            args.json.write_text(json.dumps({
                "events": per_day * args.days, "days": args.days, "files": files,
                "bytes": size, "generate_seconds": gen_s, "pruning": pruning,
                "startup": startup, "small_files": small}, indent=2))
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
