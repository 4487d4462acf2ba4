"""Benchmarks of the spine: durable append, request/reply over the bus, SQL over the log.

    .venv/bin/python bench/bench_spine.py [--events 100000] [--json FILE]

Prints each measurement with its target and the ratio measured/target (>= 1 is good for
throughputs, <= 1 for latencies), all measured in this one run.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from event_log.store import EventStore  # noqa: E402
from schemas.events import RatingSubmitted, TaskRequested  # noqa: E402

SERVER = r"""
import sys, time
from pydantic import BaseModel
from spine.bus import Bus
class Ping(BaseModel):
    n: int
bus = Bus.open("bench_echo", durable=False)
bus.serve("bench/echo", Ping, lambda r: r)
bus.declare_alive()
print("ready", flush=True)
sys.stdin.read()
bus.close()
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def events(n: int):
    users = [f"user{i}" for i in range(50)]
    out = []
    for i in range(n):
        if i % 10 == 0:
            out.append(TaskRequested(source="bench", user_id=users[i % 50],
                                     instruction="grab me a snack"))
        else:
            out.append(RatingSubmitted(source="bench", user_id=users[i % 50],
                                       score=1 if i % 3 else -1, query=f"q{i}"))
    return out


def bench_store_append(n: int, batch: int) -> float:
    evs = events(n)
    raws = [(e.model_dump_json().encode(), f"steerposer/events/{e.type}/{e.routing_key}")
            for e in evs]
    with tempfile.TemporaryDirectory() as d:
        store = EventStore(Path(d), roll_events=10**9, roll_seconds=10**9)
        t = time.perf_counter()
        for i in tqdm(range(0, n, batch), desc=f"append (batch {batch}, fsync)", leave=False):
            store.append(raws[i:i + batch])
        dt = time.perf_counter() - t
        store.close()
    return n / dt


def bench_bus_append(n: int) -> float:
    """Producer process -> router -> event_log process -> acks back: events/s."""
    from spine.bus import Bus, open_router
    from spine.settings import CommonSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory() as d:
        env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint, "STEERPOSER_DATA_DIR": d}
        os.environ.update({"STEERPOSER_ZENOH_ROUTER": endpoint})
        router = open_router(CommonSettings(zenoh_router=endpoint))
        log = subprocess.Popen([sys.executable, "-m", "event_log"], env=env, cwd=REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        bus = Bus.open("bench", CommonSettings(zenoh_router=endpoint))
        try:
            assert bus.wait_alive("event_log", 30), "event_log did not start"
            evs = events(n)
            t = time.perf_counter()
            for e in tqdm(evs, desc="publish over the bus", leave=False):
                bus.publish(e)
            assert bus.flush(120), f"{bus.pending} events not acknowledged"
            dt = time.perf_counter() - t
        finally:
            bus.close()
            log.terminate()
            log.wait(20)
            router.close()
    return n / dt


def bench_request_reply(n: int) -> tuple[float, float]:
    from pydantic import BaseModel

    from spine.bus import Bus, open_router
    from spine.settings import CommonSettings

    class Ping(BaseModel):
        n: int

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint}
    router = open_router(CommonSettings(zenoh_router=endpoint))
    server = subprocess.Popen([sys.executable, "-c", SERVER], env=env, cwd=REPO,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    bus = Bus.open("bench", CommonSettings(zenoh_router=endpoint), durable=False)
    try:
        assert server.stdout.readline().strip() == "ready"
        assert bus.wait_alive("bench_echo", 30)
        for i in range(100):  # warm up routes and the querier
            bus.request("bench/echo", Ping(n=i), Ping)
        lat = []
        for i in tqdm(range(n), desc="request/reply", leave=False):
            t = time.perf_counter()
            bus.request("bench/echo", Ping(n=i), Ping)
            lat.append(time.perf_counter() - t)
    finally:
        bus.close()
        server.stdin.close()
        server.wait(10)
        router.close()
    lat.sort()
    return lat[len(lat) // 2] * 1e3, lat[int(len(lat) * 0.99)] * 1e3


def bench_query(n: int) -> float:
    evs = events(n)
    raws = [(e.model_dump_json().encode(), f"steerposer/events/{e.type}/{e.routing_key}")
            for e in evs]
    with tempfile.TemporaryDirectory() as d:
        store = EventStore(Path(d), roll_events=10**9, roll_seconds=10**9)
        for i in range(0, n, 10_000):
            store.append(raws[i:i + 10_000])
            store.roll()
        sql = ("select user_id, type, count(*) n, avg(try_cast(payload->>'$.score' as double)) "
               "s from events group by all order by n desc")
        store.query(sql)  # warm
        times = []
        for _ in range(10):
            t = time.perf_counter()
            store.query(sql)
            times.append(time.perf_counter() - t)
        store.close()
    return statistics.median(times) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--events", type=int, default=100_000)
    ap.add_argument("--requests", type=int, default=2000)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    results = []

    def report(name, value, unit, target, higher_is_better):
        ratio = value / target if higher_is_better else target / value
        results.append({"measure": name, "value": round(value, 3), "unit": unit,
                        "target": target, "ratio": round(ratio, 2),
                        "meets_target": ratio >= 1})
        sign = ">=" if higher_is_better else "<="
        print(f"{name:48s} {value:12.2f} {unit:8s} target {sign} {target:<8} "
              f"ratio {ratio:5.2f} {'ok' if ratio >= 1 else 'MISSED'}", flush=True)

    report("durable append, store, batch 1000 (events/s)",
           bench_store_append(args.events, 1000), "ev/s", 20_000, True)
    report("durable append, store, batch 100 (events/s)",
           bench_store_append(args.events // 4, 100), "ev/s", 20_000, True)
    report("durable append over the bus, acked (events/s)",
           bench_bus_append(min(args.events, 50_000)), "ev/s", 20_000, True)
    p50, p99 = bench_request_reply(args.requests)
    report("request/reply p50 over the bus (ms)", p50, "ms", 1.0, False)
    report("request/reply p99 over the bus (ms)", p99, "ms", 5.0, False)
    report(f"group-by query over {args.events} events (ms)", bench_query(args.events), "ms",
           500.0, False)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
