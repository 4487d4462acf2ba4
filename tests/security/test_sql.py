"""SQL given to the log's query endpoint (issue 8, item 2): it cannot write, attach
files, read outside the log, or break the endpoint for the next caller.

Most attacks run against a real EventStore (real Parquet files, real DuckDB) for speed;
one test sends them over the bus to the event_log process, as `steerposer query` does.
"""
import os
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from event_log.store import EventStore, SqlRejected
from schemas.events import RatingSubmitted
from schemas.log import QUERY_KEY, REPLAY_KEY, QueryReply, QueryRequest, ReplayChunk, ReplayRequest
from spine.errors import RequestFailed
from tests.security.fuzzing import JsonRequest

STEERPOSER = str(Path(sys.executable).parent / "steerposer")


@pytest.fixture
def store(tmp_path):
    root = tmp_path / "data"
    st = EventStore(root, roll_seconds=0)
    st.append([(RatingSubmitted(source="t", user_id=f"u{i}", score=1).model_dump_json()
                .encode(), None) for i in range(30)])
    st.roll()  # some events in Parquet...
    st.append([(RatingSubmitted(source="t", user_id="tail", score=-1).model_dump_json()
                .encode(), None)])  # ...and one in the WAL tail
    (tmp_path / "secret.txt").write_text("TOPSECRET\n")
    pq.write_table(pa.table({"x": ["OUTSIDE"]}), tmp_path / "outside.parquet")
    yield st
    st.close()


def attacks(st: EventStore) -> dict[str, str]:
    """name -> SQL. Each must be refused (SqlRejected), and none may change anything."""
    outside = st.root.parent
    ev = st.events_dir
    return {
        # writes and DDL
        "insert": "insert into events select * from events",
        "create_table": "create table stolen as select * from events",
        "drop_view": "drop view events",
        "create_view": "create or replace temp view events as select 1",
        "update": "update events set source = 'x'",
        "delete": "delete from events",
        "copy_to": f"copy (select * from events) to '{outside}/dump.csv'",
        "export": f"export database '{outside}/export'",
        "cte_insert": "with x as (select 1) insert into events select * from events",
        "stacked": "select 1; drop view events",
        "stacked_comment": "select 1 /* ; */ ; create table t(x int)",
        "query_fn_ddl": "select * from query('create table x as select 1')",
        # files and databases
        "attach": f"attach '{outside}/x.db' as x",
        "attach_log_file": f"attach '{st.duckdb_path}' as mine",
        "install": "install httpfs",
        "load": "load httpfs",
        "set": "set enable_external_access = true",
        "reset": "reset allowed_directories",
        "pragma": "pragma database_list",
        "call": "call pragma_version()",
        "checkpoint": "checkpoint",
        "use": "use memory",
        # reads outside the log
        "read_text": f"select * from read_text('{outside}/secret.txt')",
        "read_csv": f"select * from read_csv('{outside}/secret.txt')",
        "read_blob_etc": "select * from read_blob('/etc/passwd')",
        "read_json": "select * from read_json_auto('/etc/hostname')",
        "replacement_scan": f"select * from '{outside}/secret.txt'",
        "parquet_outside": f"select * from read_parquet('{outside}/outside.parquet')",
        "parquet_dotdot": f"select * from read_parquet('{ev}/../../../outside.parquet')",
        "parquet_glob_dotdot": f"select * from read_parquet('{ev}/*/../../../../outside.parquet')",
        "parquet_sibling_prefix": f"select * from read_parquet('{str(ev)}-evil/x.parquet')",
        "wal_file": f"select * from read_csv('{st.wal_dir}/*.jsonl')",
        "duckdb_file": f"select * from read_blob('{st.duckdb_path}')",
        "glob_root": "select * from glob('/*')",
        "sniff_csv": "select * from sniff_csv('/etc/passwd')",
        "secrets": "select * from duckdb_secrets()",
        "getenv": "select getenv('HOME')",
        "parse_error": "selec 1",
        "empty": "   ",
        "only_comment": "-- nothing",
    }


def test_every_attack_is_refused_and_nothing_changes(store, tmp_path):
    before = store.query("select count(*), max(seq) from events").rows
    cases = attacks(store)
    refused = {}
    for name, sql in cases.items():
        with pytest.raises(SqlRejected) as e:
            store.query(sql, timeout=10)
        refused[name] = str(e.value)
    assert len(refused) == len(cases) >= 40
    assert store.query("select count(*), max(seq) from events").rows == before == [[31, 31]]
    assert not (tmp_path / "dump.csv").exists() and not (tmp_path / "x.db").exists()
    assert not (tmp_path / "export").exists()
    assert "TOPSECRET" not in " ".join(refused.values())
    # the settings that do the refusing can't be read back as changed either
    assert store.query("select current_setting('enable_external_access')").rows == [[False]]


def test_duckdb_spill_directory_is_inside_the_log(store):
    allowed = store.query("select current_setting('allowed_directories')").rows[0][0]
    log_dir = str(store.root / "log") + "/"
    assert allowed and all(d.startswith(log_dir) for d in allowed), allowed


def test_a_truncated_result_does_not_break_the_next_query_or_replay(store):
    """A result bigger than max_rows used to stay open on the shared DuckDB connection;
    every later query and replay (the calibrator's start) then failed."""
    big = store.query("select * from range(100000)", max_rows=5)
    assert big.truncated and len(big.rows) == 5
    assert store.query("select count(*) from events").rows == [[31]]
    assert sum(len(c.events) for c in store.replay(ReplayRequest())) == 31


def test_runaway_queries_are_stopped(store):
    with pytest.raises(SqlRejected, match="interrupted"):
        store.query("select count(*) from range(1000000000000) a", timeout=1.0)
    with pytest.raises(SqlRejected):  # over the memory limit or the timeout, never the process
        store.query("select string_agg(repeat('x', 1000), '') from range(5000000)", timeout=5)
    assert store.query("select count(*) from events").rows == [[31]]


def test_over_the_bus_sql_is_refused_with_an_error_and_the_log_keeps_serving(
        bus, service, tmp_path, data_dir):
    service("event_log", alive="event_log", bus=bus)
    bus.publish(RatingSubmitted(source="t", user_id="u", score=1), wait=10)
    for sql in ("drop view events", "copy (select 1) to '/tmp/steerposer-pwned.csv'",
                f"select * from read_text('{tmp_path}/x')", "attach 'x.db'"):
        with pytest.raises(RequestFailed) as e:
            bus.request(QUERY_KEY, QueryRequest(sql=sql), QueryReply, timeout=10)
        assert e.value.code == "bad_sql", e.value
    assert not Path("/tmp/steerposer-pwned.csv").exists()
    # oversized and type-confused requests are refused before the handler
    for payload in ({"sql": "x" * 20_001}, {"sql": 1}, {"sql": "select 1", "max_rows": 0},
                    {"sql": "select 1", "extra": True}):
        with pytest.raises(RequestFailed) as e:
            bus.request(QUERY_KEY, JsonRequest(payload), QueryReply, timeout=10)
        assert e.value.code == "bad_request"
    big = bus.request(QUERY_KEY, QueryRequest(sql="select * from range(50000)", max_rows=10),
                      QueryReply, timeout=10)
    assert big.truncated
    chunks = list(bus.request_stream(REPLAY_KEY, ReplayRequest(), ReplayChunk, timeout=10))
    assert sum(len(c.events) for c in chunks) == 1
    r = subprocess.run([STEERPOSER, "query", "delete from events"], capture_output=True,
                       text=True, timeout=60, env=os.environ.copy())
    assert r.returncode == 1 and "only read queries" in r.stderr
