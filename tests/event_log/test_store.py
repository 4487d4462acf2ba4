"""EventStore on real files: WAL, Parquet, DuckDB. No bus."""
import json
import os
from datetime import UTC, datetime, timedelta
from pathlib import Path

import duckdb
import pyarrow.parquet as pq
import pytest

from event_log.store import EventStore, SqlRejected
from schemas.events import RatingSubmitted, TaskRequested
from schemas.log import ReplayRequest


def raw(event):
    return event.model_dump_json().encode(), f"steerposer/events/{event.type}/{event.routing_key}"


def ratings(n, user="u1"):
    return [RatingSubmitted(source="test", user_id=user, score=1 if i % 2 else -1,
                            query=f"q{i}") for i in range(n)]


def test_append_dedups_within_and_across_batches(tmp_path):
    store = EventStore(tmp_path)
    evs = ratings(10)
    first = store.append([raw(e) for e in evs] + [raw(evs[0])])
    assert [r.status for r in first] == ["ok"] * 10 + ["dup"]
    again = store.append([raw(e) for e in evs[:3]])
    assert [r.status for r in again] == ["dup"] * 3
    assert store.query("select count(*), count(distinct event_id) from events").rows == [[10, 10]]


def test_roll_writes_partitioned_parquet_and_deletes_wal(tmp_path):
    store = EventStore(tmp_path)
    store.append([raw(e) for e in ratings(5)])
    store.append([raw(TaskRequested(source="test", user_id="u1", instruction="grab a snack"))])
    assert store.roll() == 6
    files = sorted(p.relative_to(store.events_dir).as_posix()
                   for p in store.events_dir.rglob("*.parquet"))
    today = datetime.now(UTC).strftime("%Y-%m-%d")
    assert {f.rsplit("/", 1)[0] for f in files} == {
        f"date={today}/type=rating_submitted", f"date={today}/type=task_requested"}
    assert not list(store.events_dir.rglob("*.tmp"))
    assert all(os.path.getsize(p) == 0 for p in store.wal_dir.glob("*.jsonl"))
    assert sum(pq.read_table(store.events_dir / f).num_rows for f in files) == 6
    # Parquet and tail are one view
    store.append([raw(e) for e in ratings(2, user="u2")])
    assert store.query("select user_id, count(*) from events group by 1 order by 1").rows == [
        ["u1", 6], ["u2", 2]]


def test_recovery_after_crash_keeps_everything_once(tmp_path):
    store = EventStore(tmp_path)
    evs = ratings(20)
    store.append([raw(e) for e in evs[:10]])
    store.roll()
    store.append([raw(e) for e in evs[10:]])
    # no close(): as if killed. A torn last line is what a crash mid-write leaves.
    wal = max(store.wal_dir.glob("wal-*.jsonl"))
    with open(wal, "ab") as fh:
        fh.write(b'99999\t{"type": "rating_sub')
    reopened = EventStore(tmp_path)
    assert reopened.query("select count(*), count(distinct event_id), max(seq) from events"
                          ).rows == [[20, 20, 20]]
    assert not wal.read_bytes().endswith(b"rating_sub")
    # retries of stored events stay duplicates after recovery
    assert {r.status for r in reopened.append([raw(e) for e in evs])} == {"dup"}


def test_crash_between_parquet_rename_and_wal_delete(tmp_path):
    store = EventStore(tmp_path)
    evs = ratings(8)
    store.append([raw(e) for e in evs])
    wal = max(store.wal_dir.glob("wal-*.jsonl"))
    kept = wal.read_bytes()
    store.roll()
    wal.write_bytes(kept)  # the segment "survived" the crash
    reopened = EventStore(tmp_path)
    assert reopened.query("select count(*), count(distinct event_id) from events").rows == [[8, 8]]


def test_malformed_payloads_become_error_events(tmp_path):
    store = EventStore(tmp_path)
    bad = [(b"not json", "steerposer/events/rating_submitted/u"),
           (b'{"type": "rating_submitted", "source": "x", "user_id": "u", "score": 9}',
            "steerposer/events/rating_submitted/u"),
           (raw(ratings(1)[0])[0], "steerposer/events/task_requested/u")]  # key lies
    results = store.append(bad)
    assert [r.status for r in results] == ["rejected"] * 3
    assert "binary score" in results[1].reason
    assert "key says type 'task_requested'" in results[2].reason
    errors = store.query("select payload from events where type = 'error_raised'").rows
    assert len(errors) == 3
    # the same bad payload re-sent is one error, not two
    store.append(bad[:1])
    assert store.query("select count(*) from events where type='error_raised'").rows == [[3]]


@pytest.mark.parametrize("sql", [
    "insert into events select * from events",
    "delete from events",
    "drop view events",
    "create table x as select 1",
    "copy (select * from events) to '/tmp/steal.csv'",
    "attach '/tmp/other.duckdb' as o",
    "select * from read_csv('/etc/passwd')",
    "select * from read_text('/etc/hostname')",
    "install httpfs",
    "set enable_external_access = true",
    "pragma database_list",
    "select 1; select 2",
    "select * from glob('/*')",
])
def test_sql_that_is_not_a_read_of_the_log_is_rejected(tmp_path, sql):
    store = EventStore(tmp_path)
    with pytest.raises(SqlRejected):
        store.query(sql)
    assert not os.path.exists("/tmp/steal.csv")


def test_sql_can_read_payload_json(tmp_path):
    store = EventStore(tmp_path)
    store.append([raw(e) for e in ratings(4)])
    rows = store.query("select payload->>'$.query' q from events order by seq").rows
    assert [r[0] for r in rows] == ["q0", "q1", "q2", "q3"]


def test_replay_filters_and_orders(tmp_path):
    store = EventStore(tmp_path)
    a, b = ratings(5, "alice"), ratings(5, "bob")
    for x, y in zip(a, b):
        store.append([raw(x), raw(y)])
    store.roll()
    store.append([raw(e) for e in ratings(2, "alice")])
    chunks = list(store.replay(ReplayRequest(user_id="alice", chunk=3)))
    events = [json.loads(e) for c in chunks for e in c.events]
    assert len(events) == 7 and {e["user_id"] for e in events} == {"alice"}
    seqs = [s for c in chunks for s in (c.first_seq, c.last_seq)]
    assert seqs == sorted(seqs)
    assert chunks[-1].done
    future = datetime.now(UTC) + timedelta(days=1)
    assert list(store.replay(ReplayRequest(since=future)))[0].events == []
    assert len(list(store.replay(ReplayRequest(types=["task_requested"])))[0].events) == 0


def test_duckdb_file_has_an_events_view(tmp_path):
    store = EventStore(tmp_path)
    store.append([raw(e) for e in ratings(3)])
    store.roll()
    store.close()
    con = duckdb.connect(str(store.duckdb_path), read_only=True)
    assert con.execute("select count(*) from events").fetchone() == (3,)


def _three_days_two_types(store):
    """Events on 2026-12-01..03, ratings (users u0-u2) and tasks, rolled in two goes:
    12 Parquet files, two of them for (12-02, rating_submitted)."""
    for roll in range(2):
        batch = []
        for day in (1, 2, 3):
            ts = datetime(2026, 12, day, 12, roll, tzinfo=UTC)
            for i in range(3):
                batch.append(raw(RatingSubmitted(source="t", user_id=f"u{i}", score=1,
                                                 query=f"q{roll}", ts=ts)))
            batch.append(raw(TaskRequested(source="t", user_id="u0", instruction="snack",
                                           ts=ts)))
        store.append(batch)
        store.roll()


def test_a_date_and_type_filter_reads_only_the_matching_files(tmp_path):
    """The view prunes by partition: a filter on `date` and `type` opens only the files
    under those directories (counted by DuckDB's own EXPLAIN ANALYZE), and answers as
    reading everything would."""
    store = EventStore(tmp_path)
    _three_days_two_types(store)
    files = [p.relative_to(store.events_dir).as_posix()
             for p in store.events_dir.rglob("*.parquet")]
    assert len(files) == 12

    def under(date=None, etype=None):
        return sum(1 for f in files if (date is None or f"date={date}/" in f)
                   and (etype is None or f"/type={etype}/" in f))

    day, one_type = "date = '2026-12-02'", "type = 'rating_submitted'"
    cases = {
        f"select count(*) from events where {day} and {one_type}":
            under("2026-12-02", "rating_submitted"),
        f"select count(*) from events where {one_type}": under(etype="rating_submitted"),
        f"select count(*) from events where {day}": under("2026-12-02"),
        "select count(*) from events where date >= '2026-12-02' and user_id = 'u1'":
            under("2026-12-02") + under("2026-12-03"),
        "select count(*) from events": len(files),
    }
    for sql, expected in cases.items():
        assert store.files_read(sql) == expected, sql
    assert cases[f"select count(*) from events where {day} and {one_type}"] == 2
    # the same answers as the rows themselves say (ts of each row, not its directory)
    assert store.query(f"select count(*) from events where {day} and {one_type}").rows == [[6]]
    assert store.query("select count(*) from events where cast(timezone('UTC', ts) as date)"
                       " = '2026-12-02' and type = 'rating_submitted'").rows == [[6]]
    # and the tail (not rolled yet) is in the view with its date too
    store.append([raw(RatingSubmitted(source="t", user_id="u1", score=1, query="tail",
                                      ts=datetime(2026, 12, 2, 23, 59, tzinfo=UTC)))])
    assert store.query(f"select count(*) from events where {day} and {one_type}").rows == [[7]]
    assert store.query("select max(date) from events").rows == [["2026-12-03"]]


def test_a_replay_of_a_time_window_opens_only_that_window_s_days(tmp_path):
    store = EventStore(tmp_path)
    _three_days_two_types(store)
    since = datetime(2026, 12, 3, tzinfo=UTC)
    events = [json.loads(e) for c in store.replay(ReplayRequest(since=since)) for e in c.events]
    assert len(events) == 8 and all(e["ts"].startswith("2026-12-03") for e in events)
    assert store.files_read("select seq from events where ts >= '2026-12-03' and "
                            "date >= '2026-12-03'") == 4
    assert store.files_read("select seq from events where ts >= '2026-12-03'") == 12


def test_the_duckdb_file_prunes_too(tmp_path):
    store = EventStore(tmp_path)
    _three_days_two_types(store)
    store.close()
    con = duckdb.connect(str(store.duckdb_path), read_only=True)
    assert con.execute("select count(*) from events where date = '2026-12-01' "
                       "and type = 'task_requested'").fetchone() == (2,)
    plan = con.execute("explain analyze select count(*) from events where "
                       "date = '2026-12-01' and type = 'task_requested'").fetchall()[0][1]
    assert "Total Files Read: 2" in plan


def test_compaction_merges_a_partition_into_one_file_and_keeps_every_event_once(tmp_path):
    store = EventStore(tmp_path)
    published = []
    for i in range(6):  # six rolls: six small files in today's rating partition
        published += ratings(5, user=f"u{i}")
        store.append([raw(e) for e in published[-5:]])
        store.roll()
    store.append([raw(e) for e in ratings(2, user="tail")])  # and a tail, not rolled
    before = store.query("select seq, event_id, user_id from events order by seq").rows
    [(part, n)] = store.partitions_to_compact(min_files=4)
    assert n == 6 and store.partitions_to_compact(min_files=7) == []
    assert store.compact(part) == 6
    files = list(part.glob("*.parquet"))
    assert len(files) == 1 and files[0].name.startswith("compacted-")
    assert store.status().parquet_files == 1
    assert store.query("select seq, event_id, user_id from events order by seq").rows == before
    # later rolls add files beside it, and the next merge takes the merged file in too
    store.roll()
    assert len(list(part.glob("*.parquet"))) == 2 and store.compact(part) == 2
    store.close()
    again = EventStore(tmp_path)   # a restart reads the merged file's ids: no duplicates
    assert again.query("select seq, event_id, user_id from events order by seq").rows == before
    assert [r.status for r in again.append([raw(published[0])])] == ["dup"]


def test_a_crash_between_merge_and_deleting_its_sources_is_finished_on_recovery(
        tmp_path, monkeypatch):
    store = EventStore(tmp_path)
    for i in range(3):
        store.append([raw(e) for e in ratings(4, user=f"u{i}")])
        store.roll()
    [(part, _)] = store.partitions_to_compact(min_files=2)
    sources = sorted(part.glob("*.parquet"))
    monkeypatch.setattr(Path, "unlink", lambda self, *a, **k: (_ for _ in ()).throw(
        OSError("crash before the sources are gone")))
    with pytest.raises(OSError):
        store.compact(part)
    monkeypatch.undo()
    assert all(f.exists() for f in sources) and len(list(part.glob("compacted-*"))) == 1
    # as if killed here: every event is in two files on disk
    recovered = EventStore(tmp_path)
    assert [f.name for f in part.glob("*.parquet")] == [
        f.name for f in part.glob("compacted-*.parquet")]
    assert recovered.query("select count(*), count(distinct event_id) from events").rows == [
        [12, 12]]
