"""Benchmarks of the calibrator: alpha update after one rating, full replay.

    .venv/bin/python bench/bench_calibrator.py [--ratings 100000] [--bus]

- update: a user with 200 rated interactions whose projections are known gets one more
  rating (+ its projections); time to apply both and compute the new AlphaUpdated.
- replay: the event log holds N ratings and their N ProjectionsComputed events (30 layers,
  as on the default model); time to rebuild the calibrator's state from it and compute
  every user's alpha. In process (DuckDB read + parse + apply) and, with --bus, through a
  real event_log process over Zenoh (the path the service takes on start).
"""
from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from event_log.store import EventStore  # noqa: E402
from schemas.events import (  # noqa: E402
    ProjectionsComputed,
    RatingSubmitted,
    SteeringVectorTrained,
    parse_event,
)
from schemas.log import ReplayRequest  # noqa: E402
from services.calibrator.state import CalibratorState  # noqa: E402

LAYERS = 30
TYPES = ["task_requested", "episode_closed", "rating_submitted", "projections_computed",
         "steering_vector_trained", "alpha_updated"]


def vector_event():
    return SteeringVectorTrained(source="bench", concept="healthiness", vector_id="vec1",
                                 path="x", method="pca", model_id="m", num_layers=LAYERS,
                                 hidden_size=576, token_position="last", dataset_hash="h",
                                 n_pairs=40)


def rated(user: str, i: int, rng) -> tuple[RatingSubmitted, ProjectionsComputed]:
    liked = i % 2 == 0
    r = RatingSubmitted(source="bench", user_id=user, score=1 if liked else -1,
                        origin="import", query=f"request {i}", continuation=f"thing {i}")
    values = rng.normal(2.0 if liked else -1.0, 1.0, LAYERS)
    p = ProjectionsComputed(source="bench", user_id=user, rating_event_id=r.event_id,
                            concept="healthiness", vector_id="vec1",
                            layer_ids=list(range(LAYERS)), first=[float(v) for v in values],
                            second=[0.0] * LAYERS)
    return r, p


def bench_update(repeats: int = 200) -> float:
    rng = np.random.default_rng(0)
    state = CalibratorState()
    state.apply(vector_event())
    for i in range(200):
        for e in rated("ann", i, rng):
            state.apply(e)
    pending = [rated("ann", 1000 + i, rng) for i in range(repeats)]
    times = []
    for r, p in pending:
        t = time.perf_counter()
        state.apply(r)
        state.apply(p)
        res = state.alpha("ann", "healthiness")
        times.append(time.perf_counter() - t)
    assert res.n_ratings == 200 + repeats
    return statistics.median(times) * 1e3


def fill_store(root: Path, n: int) -> None:
    rng = np.random.default_rng(1)
    store = EventStore(root, roll_events=10**9, roll_seconds=10**9)
    store.append([(vector_event().model_dump_json().encode(), None)])
    batch = []
    for i in tqdm(range(n), desc="writing the log", leave=False):
        for e in rated(f"user{i % 100}", i, rng):
            batch.append((e.model_dump_json().encode(), None))
        if len(batch) >= 20_000:
            store.append(batch)
            store.roll()
            batch = []
    if batch:
        store.append(batch)
        store.roll()
    store.close()


def rebuild(events) -> CalibratorState:
    state = CalibratorState()
    for raw in events:
        state.apply(parse_event(raw))
    for u in state.user_ratings:
        state.alpha(u, "healthiness")
    return state


def bench_replay_in_process(root: Path, n: int) -> float:
    store = EventStore(root)
    t = time.perf_counter()
    events = (e for c in store.replay(ReplayRequest(types=TYPES)) for e in c.events)
    state = rebuild(events)
    dt = time.perf_counter() - t
    assert len(state.ratings) == n, len(state.ratings)
    store.close()
    return dt


def bench_replay_bus(root: Path, n: int) -> float:
    from schemas.log import REPLAY_KEY, ReplayChunk
    from spine.bus import Bus, open_router
    from spine.settings import CommonSettings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    settings = CommonSettings(zenoh_router=endpoint)
    router = open_router(settings)
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint, "STEERPOSER_DATA_DIR": str(root)}
    log = subprocess.Popen([sys.executable, "-m", "event_log"], env=env, cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus = Bus.open("bench", settings, durable=False)
    try:
        assert bus.wait_alive("event_log", 120)
        t = time.perf_counter()
        events = (e for c in bus.request_stream(REPLAY_KEY, ReplayRequest(types=TYPES),
                                                ReplayChunk, timeout=600) for e in c.events)
        state = rebuild(events)
        dt = time.perf_counter() - t
        assert len(state.ratings) == n
    finally:
        bus.close()
        log.terminate()
        log.wait(30)
        router.close()
    return dt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ratings", type=int, default=100_000)
    ap.add_argument("--bus", action="store_true", help="also replay through event_log")
    args = ap.parse_args()

    def report(name, value, unit, target):
        ratio = target / value
        print(f"{name:55s} {value:10.2f} {unit:3s} target <= {target:<6} ratio {ratio:6.2f} "
              f"{'ok' if ratio >= 1 else 'MISSED'}", flush=True)

    report("alpha update after one rating, projections known (ms)", bench_update(), "ms", 50)
    with tempfile.TemporaryDirectory() as d:
        fill_store(Path(d), args.ratings)
        report(f"full replay of {args.ratings} ratings, in process (s)",
               bench_replay_in_process(Path(d), args.ratings), "s", 10)
        if args.bus:
            report(f"full replay of {args.ratings} ratings, over the bus (s)",
                   bench_replay_bus(Path(d), args.ratings), "s", 10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
