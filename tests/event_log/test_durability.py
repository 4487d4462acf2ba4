"""The event log over a real Zenoh router, as real processes, with kill -9."""
import json
import subprocess
import sys
import time

from schemas.events import RatingSubmitted
from schemas.log import QUERY_KEY, STATUS_KEY, LogStatus, QueryReply, QueryRequest, StatusRequest
from tests.conftest import REPO
from tests.helpers.waiting import wait_for

PRODUCER = str(REPO / "tests" / "helpers" / "producer.py")


def run_producer(source, n, acked_file, *options, **kw):
    return subprocess.Popen([sys.executable, PRODUCER, source, str(n), str(acked_file),
                             *options], cwd=REPO, **kw)


def sql(bus, q):
    return bus.request(QUERY_KEY, QueryRequest(sql=q), QueryReply, timeout=30).rows


def counts(bus, source):
    return sql(bus, f"select count(*), count(distinct event_id) from events "
                    f"where source = '{source}'")[0]



def test_two_producers_land_exactly_once_in_parquet(bus, service, tmp_path, data_dir):
    log = service("event_log", alive="event_log", bus=bus,
                  env={"STEERPOSER_LOG_ROLL_SECONDS": "0.5"})
    procs = [run_producer(f"prod{i}", 3000, tmp_path / f"acked{i}.txt") for i in range(2)]
    assert [p.wait(120) for p in procs] == [0, 0]
    for i in range(2):
        assert counts(bus, f"prod{i}") == [3000, 3000]
    # rolled to Parquet (partitioned by date and type), not just sitting in the WAL
    assert wait_for(lambda: bus.request(STATUS_KEY, StatusRequest(), LogStatus).wal_events == 0,
                    timeout=20)
    files = list((data_dir / "log" / "events").rglob("*.parquet"))
    assert files and all("type=rating_submitted" in str(f) for f in files)
    import pyarrow.parquet as pq
    ids = [i for f in files for i in pq.read_table(f, columns=["event_id"])
           .column("event_id").to_pylist()]
    assert len(ids) == len(set(ids)) == 6000
    assert log.alive


def test_events_published_while_the_log_is_down_arrive_after_it_starts(bus, service, tmp_path):
    producer = run_producer("early", 500, tmp_path / "acked.txt")
    time.sleep(2.0)  # the producer has published everything into the void by now
    assert producer.poll() is None, "producer must still be waiting for acknowledgements"
    service("event_log", alive="event_log", bus=bus)
    assert producer.wait(120) == 0
    assert counts(bus, "early") == [500, 500]


def test_kill9_mid_burst_loses_no_acknowledged_event_and_duplicates_none(
        bus, service, tmp_path):
    acked_file = tmp_path / "acked.txt"
    log = service("event_log", alive="event_log", bus=bus)
    # Paced (>= 5 s for the burst): unpaced, a fast machine acknowledged all 10,000
    # between two polls, and the kill landed after the burst.
    producer = run_producer("burst", 10_000, acked_file, "--every", "0.0005")
    assert wait_for(lambda: acked_file.exists() and
                    len(acked_file.read_text().splitlines()) >= 2000, timeout=60)
    log.kill9()
    acked_before_kill = set(acked_file.read_text().split())
    assert 2000 <= len(acked_before_kill) < 10_000, "the kill must land mid-burst"
    time.sleep(1.0)  # the producer keeps publishing into a log that is gone
    service("event_log", alive="event_log", bus=bus)
    assert producer.wait(180) == 0, "every event must be acknowledged after the restart"
    stored = {r[0] for r in sql(bus, "select event_id from events where source='burst'")}
    assert acked_before_kill <= stored
    assert counts(bus, "burst") == [10_000, 10_000]


def test_kill9_of_log_and_producer_keeps_what_was_acknowledged(bus, service, tmp_path):
    acked_file = tmp_path / "acked.txt"
    log = service("event_log", alive="event_log", bus=bus)
    producer = run_producer("victim", 10_000, acked_file)
    assert wait_for(lambda: acked_file.exists() and
                    len(acked_file.read_text().splitlines()) >= 1000, timeout=60)
    log.kill9()
    producer.kill()  # nobody is left to retry: only what was fsynced can be there
    producer.wait(10)
    acked = set(acked_file.read_text().split())
    service("event_log", alive="event_log", bus=bus)
    stored = {r[0] for r in sql(bus, "select event_id from events where source='victim'")}
    assert acked <= stored
    n, distinct = counts(bus, "victim")
    assert n == distinct


def test_malformed_payloads_are_recorded_and_the_log_keeps_running(bus, service):
    log = service("event_log", alive="event_log", bus=bus)
    hostile = []
    for i in range(1000):
        kind = i % 5
        if kind == 0:
            hostile.append(("steerposer/events/rating_submitted/x", f"garbage {i}".encode()))
        elif kind == 1:
            hostile.append(("steerposer/events/rating_submitted/x",
                            json.dumps({"type": "rating_submitted", "source": "evil",
                                        "user_id": "x", "score": 100 + i}).encode()))
        elif kind == 2:
            hostile.append(("steerposer/events/nope/x",
                            json.dumps({"type": "nope", "i": i}).encode()))
        elif kind == 3:
            hostile.append(("steerposer/events/rating_submitted/x",
                            ("[" * 5000 + str(i) + "]" * 5000).encode()))
        else:
            good = RatingSubmitted(source="evil", user_id="x", score=1)
            hostile.append(("steerposer/events/alpha_updated/x", good.model_dump_json().encode()))
    for key, payload in hostile:
        bus.publish_raw(key, payload)
    assert wait_for(lambda: sql(bus, "select count(*) from events where type='error_raised'")
                    [0][0] >= 1000, timeout=60)
    assert sql(bus, "select count(*) from events where type='error_raised'")[0][0] == 1000
    assert sql(bus, "select count(*) from events where type='rating_submitted'")[0][0] == 0
    assert log.alive
    # and it still stores good events
    bus.publish(RatingSubmitted(source="good", user_id="x", score=1), wait=10)
    assert counts(bus, "good") == [1, 1]


def test_the_log_merges_small_files_while_events_keep_arriving(bus, service, tmp_path, data_dir):
    """event_log as a process, rolling every 0.2 s (a small file per roll) and merging
    partitions of 3+ files every 0.5 s, while a producer publishes: every event once, and
    the partition ends in few files."""
    service("event_log", alive="event_log", bus=bus,
            env={"STEERPOSER_LOG_ROLL_SECONDS": "0.2", "STEERPOSER_LOG_COMPACT_MIN_FILES": "3",
                 "STEERPOSER_LOG_COMPACT_INTERVAL": "0.5"})
    producer = subprocess.Popen([sys.executable, PRODUCER, "merge", "1000",
                                 str(tmp_path / "acked.txt"), "--every", "0.002"], cwd=REPO)
    assert producer.wait(120) == 0
    part = data_dir / "log" / "events"
    assert wait_for(lambda: bus.request(STATUS_KEY, StatusRequest(), LogStatus).wal_events == 0,
                    timeout=20)
    assert wait_for(lambda: len(list(part.rglob("*.parquet"))) < 3, timeout=20), \
        sorted(p.name for p in part.rglob("*.parquet"))
    assert any(p.name.startswith("compacted-") for p in part.rglob("*.parquet"))
    assert counts(bus, "merge") == [1000, 1000]
    status = bus.request(STATUS_KEY, StatusRequest(), LogStatus)
    assert status.parquet_files == len(list(part.rglob("*.parquet")))
