"""Soak: half an hour of a busy deployment, compressed, on loopback (issue 8, item 5).

    nice -n 10 .venv/bin/python bench/bench_soak.py [--minutes 30] [--users 100]
        [--period 30] [--phases 10] [--json FILE] [--plot FILE]

`--users` users each ask the robot every `--period` seconds for `--minutes` minutes
(100 users, every 30 s, 30 min: 6,000 episodes). Each episode is what the services
publish for it: TaskRequested, two LmpCodeGenerated, TrajectoryPlanned, OutcomeRecorded,
EpisodeClosed, the user's RatingSubmitted and its ProjectionsComputed (the load generator
plays the planner, sim, CLI and llm_steer; the real event_log and calibrator run as
processes behind a real router). The episodes go out as fast as the log acknowledges
them, in `--phases` equal phases. After each phase it records the event log's and the
calibrator's resident memory, the phase's acknowledged throughput and a query's latency.

Prints each measurement with its target and the ratio (>= 1 meets it), and writes a PNG
of memory and throughput per phase.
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

from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest  # noqa: E402
from schemas.events import (  # noqa: E402
    EpisodeClosed,
    LmpCodeGenerated,
    OutcomeRecorded,
    ProjectionsComputed,
    RatingSubmitted,
    SteeringVectorTrained,
    TaskRequested,
    TrajectoryPlanned,
    parse_event,
)
from schemas.log import (  # noqa: E402
    QUERY_KEY,
    REPLAY_KEY,
    STATUS_KEY,
    LogStatus,
    QueryReply,
    QueryRequest,
    ReplayChunk,
    ReplayRequest,
    StatusRequest,
)

LAYERS = list(range(30))
SNACKS = {"apple": 1.0, "granola": 0.4, "pasta": -0.2, "chocolate": -1.0}  # "healthiness"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def episode_events(i: int, user: str, likes_healthy: bool) -> list:
    """One episode as the services would publish it, deterministic in ``i``."""
    obj = list(SNACKS)[i % len(SNACKS)]
    task = TaskRequested(source="soak", user_id=user, instruction="grab me a snack")
    ep = task.episode_id
    h = SNACKS[obj]
    liked = (h > 0) == likes_healthy
    rating = RatingSubmitted(source="soak", user_id=user, episode_id=ep,
                             score=1 if liked else -1, query=task.instruction,
                             continuation=f"The robot brought the {obj}.")
    return [
        task,
        LmpCodeGenerated(source="soak", episode_id=ep, user_id=user, lmp="decision",
                         prompt_id="decision", query=task.instruction, code=obj, ran=True),
        LmpCodeGenerated(source="soak", episode_id=ep, user_id=user, lmp="composer",
                         prompt_id="composer", query=f"grasp the {obj}",
                         code=f"execute(get_affordance_map('{obj}'))", ran=True),
        TrajectoryPlanned(source="soak", episode_id=ep, user_id=user, target_object=obj,
                          waypoints=[{"position": (0.4, 0.1 * k, 0.3)} for k in range(8)]),
        OutcomeRecorded(source="soak", episode_id=ep, user_id=user, completed=True,
                        grasped_object=obj, lifted=True),
        EpisodeClosed(source="soak", episode_id=ep, user_id=user, instruction=task.instruction,
                      chosen_object=obj, grasped_object=obj, success=True,
                      alpha={"healthiness": 0.0}),
        # the projections before the rating: the calibrator then never asks llm_steer
        ProjectionsComputed(source="soak", user_id=user, rating_event_id=rating.event_id,
                            concept="healthiness", vector_id="soak-vec", layer_ids=LAYERS,
                            first=[h + 0.01 * ((i * 7 + k) % 13) for k in LAYERS]),
        rating,
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated duration")
    ap.add_argument("--users", type=int, default=100)
    ap.add_argument("--period", type=float, default=30.0, help="seconds between a user's asks")
    ap.add_argument("--phases", type=int, default=10)
    ap.add_argument("--catch-up-timeout", type=float, default=600.0,
                    help="how long the calibrator may take to count every rating (s)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path, default=REPO / "results" / "bench_soak.png")
    args = ap.parse_args()
    if min(args.minutes, args.users, args.period, args.phases) <= 0:
        ap.error("--minutes, --users, --period and --phases must be positive")

    from spine.bus import Bus
    from spine.errors import RequestFailed
    from spine.settings import CommonSettings

    n_episodes = int(args.users * args.minutes * 60 / args.period)
    per_phase = max(1, n_episodes // args.phases)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tmp = tempfile.TemporaryDirectory(prefix="soak-")
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint, "STEERPOSER_DATA_DIR": tmp.name,
           "STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0", "RERUN_TELEMETRY_ENABLED": "false"}
    procs = {}
    logs = {}

    def spawn(name, *cmd):
        # the child's log, open for its whole life (closed at the end of the run)
        logs[name] = open(Path(tmp.name) / f"{name}.log", "wb")  # noqa: SIM115
        procs[name] = subprocess.Popen([sys.executable, *cmd], env=env, cwd=REPO,
                                       stdout=logs[name], stderr=subprocess.STDOUT)

    spawn("router", "-m", "spine.router", "--listen", endpoint)
    time.sleep(1.0)
    spawn("event_log", "-m", "event_log")
    settings = CommonSettings(zenoh_router=endpoint, data_dir=Path(tmp.name))
    bus = Bus.open("soak", settings, retry_base=0.5, retry_cap=5.0)
    users = [(f"soak-user-{u:03d}", u % 2 == 0) for u in range(args.users)]
    phases = []
    published: list[str] = []

    def wait_for_calibrator(n_episodes_so_far: int) -> float:
        """Seconds until every user's alpha counts all their ratings so far."""
        want = {u: sum(1 for i in range(n_episodes_so_far) if i % len(users) == k)
                for k, (u, _) in enumerate(users)}
        t = time.perf_counter()
        deadline = time.monotonic() + args.catch_up_timeout
        behind = {u: n for u, n in want.items() if n}
        while behind and time.monotonic() < deadline:
            for u in list(behind):
                try:
                    a = bus.request(KEY_ALPHA, AlphaRequest(user_id=u, concept="healthiness"),
                                    AlphaReply, timeout=30).alphas
                except RequestFailed:  # unknown_user: the calibrator hasn't got there yet
                    break
                if a and a[0].n_ratings == want[u]:
                    behind.pop(u)
            if behind:
                time.sleep(0.2)
        if behind:
            errors = bus.request(QUERY_KEY, QueryRequest(sql=(
                "select payload->>'$.code', count(*) from events where type='error_raised' "
                "group by 1")), QueryReply, timeout=60).rows
            raise AssertionError(f"calibrator behind for {len(behind)} users after "
                                 f"{args.catch_up_timeout:g}s; errors in the log: {errors}")
        return time.perf_counter() - t

    def wait_for_roll(timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if bus.request(STATUS_KEY, StatusRequest(), LogStatus, timeout=30).wal_events == 0:
                return
            time.sleep(0.2)

    try:
        assert bus.wait_alive("event_log", 60), "event_log did not start"
        # the calibrator must know the concept before the first rating arrives
        bus.publish(SteeringVectorTrained(
            source="soak", concept="healthiness", vector_id="soak-vec", path="-", method="pca",
            model_id="soak", num_layers=30, hidden_size=576, token_position="last",
            dataset_hash="-", n_pairs=1), wait=30)
        spawn("calibrator", "-m", "services.calibrator")
        assert bus.wait_alive("calibrator", 120), "calibrator did not start"
        for phase in tqdm(range(args.phases), desc=f"soak: {n_episodes} episodes"):
            batch = []
            for k in range(per_phase):
                i = phase * per_phase + k
                user, healthy = users[i % len(users)]
                batch.extend(episode_events(i, user, healthy))
            t = time.perf_counter()
            for ev in batch:
                bus.publish(ev)
            assert bus.flush(600), f"{bus.pending} events not acknowledged in phase {phase}"
            dt = time.perf_counter() - t
            published.extend(ev.event_id for ev in batch)
            # memory at rest: the calibrator has counted every rating so far and the log
            # has rolled its WAL to Parquet (until then the un-rolled tail is in memory)
            lag = wait_for_calibrator((phase + 1) * per_phase)
            wait_for_roll()
            q = time.perf_counter()
            bus.request(QUERY_KEY, QueryRequest(sql=(
                "select user_id, count(*), avg(try_cast(payload->>'$.score' as double)) "
                "from events where type='rating_submitted' group by 1")), QueryReply, timeout=60)
            phases.append({"phase": phase, "events": len(batch), "seconds": round(dt, 2),
                           "events_per_s": round(len(batch) / dt, 1),
                           "query_ms": round((time.perf_counter() - q) * 1e3, 1),
                           "calibrator_lag_s": round(lag, 2),
                           "event_log_rss_mb": round(rss_mb(procs["event_log"].pid), 1),
                           "calibrator_rss_mb": round(rss_mb(procs["calibrator"].pid), 1)})
            tqdm.write(json.dumps(phases[-1]))
        live_alpha = {u: bus.request(KEY_ALPHA, AlphaRequest(user_id=u, concept="healthiness"),
                                     AlphaReply, timeout=30).alphas[0].alpha
                      for u, _ in users[:10]}
        # the log holds every event once
        rows = bus.request(QUERY_KEY, QueryRequest(
            sql="select count(*), count(distinct event_id) from events where source='soak'"),
            QueryReply, timeout=60).rows[0]
        stored, distinct = rows
        ids = {r[0] for r in bus.request(QUERY_KEY, QueryRequest(
            sql="select event_id from events where source='soak'", max_rows=1_000_000),
            QueryReply, timeout=120).rows}
        lost = len(set(published) - ids)
        # a clean replay of the log gives the calibrator's alphas
        from services.calibrator.service import REPLAYED_TYPES
        from services.calibrator.settings import CalibratorSettings
        from services.calibrator.state import CalibratorState, default_layers

        cs = CalibratorSettings()
        state = CalibratorState(eps=cs.eps, min_separation=cs.min_separation,
                                min_each=cs.min_each, layer_override=cs.explicit_layers())
        req = ReplayRequest(types=[t.model_fields["type"].default for t in REPLAYED_TYPES])
        for chunk in bus.request_stream(REPLAY_KEY, req, ReplayChunk, timeout=300):
            for raw in chunk.events:
                state.apply(parse_event(raw))
        state.update_vector("healthiness", "soak-vec", 30, default_layers(30))
        replay_alpha = {u: round(state.alpha(u, "healthiness").alpha, 6) for u in live_alpha}
    except BaseException:
        for name in ("event_log", "calibrator"):
            log_file = Path(tmp.name) / f"{name}.log"
            if log_file.exists():
                print(f"--- {name}.log (last lines)", file=sys.stderr)
                print("\n".join(log_file.read_text(errors="replace").splitlines()[-15:]),
                      file=sys.stderr)
        raise
    finally:
        bus.close()
        for name in ("calibrator", "event_log", "router"):
            p = procs.get(name)
            if p and p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
        for f in logs.values():
            f.close()

    # Memory growth: the least-squares slope of resident memory over events stored,
    # leaving out phase 0 (start-up allocations); one sample is noisy (allocator pools).
    import numpy as np

    stored_k = np.cumsum([p["events"] for p in phases])[1:] / 1e4
    def slope(key):
        ys = [p[key] for p in phases[1:]]
        return float(np.polyfit(stored_k, ys, 1)[0]) if len(ys) > 1 else 0.0
    growth_per_10k, calib_growth = slope("event_log_rss_mb"), slope("calibrator_rss_mb")
    rates = [p["events_per_s"] for p in phases]
    results = []

    def report(name, value, unit, target, higher_is_better):
        if higher_is_better:
            ratio = value / target
        elif value:
            ratio = target / value
        else:
            ratio = float("inf")
        results.append({"measure": name, "value": round(value, 3), "unit": unit,
                        "target": target, "ratio": round(ratio, 2), "meets_target": ratio >= 1})
        sign = ">=" if higher_is_better else "<="
        print(f"{name:58s} {value:10.2f} {unit:9s} target {sign} {target:<7} "
              f"ratio {ratio:6.2f} {'ok' if ratio >= 1 else 'MISSED'}", flush=True)

    total = sum(p["events"] for p in phases)
    print(f"\nsoak: {n_episodes} episodes ({args.users} users x {args.minutes:g} min, every "
          f"{args.period:g} s), {total} events in {sum(p['seconds'] for p in phases):.0f} s")
    for name, value in (("events lost", lost), ("events stored twice", stored - distinct)):
        print(f"{name:58s} {value:10d} {'events':9s} target == 0       "
              f"{'ok' if value == 0 else 'MISSED'}")
    # medians of three phases: one phase's rate swings 2-3x with the shared machine's load
    k = min(3, len(rates))
    report(f"throughput, median of last {k} phases / first {k}",
           statistics.median(rates[-k:]) / statistics.median(rates[:k]), "x", 0.8, True)
    report("throughput, slowest phase (ev/s, acknowledged)", min(rates), "ev/s", 2000, True)
    report("event_log memory growth after warm-up (MB / 10k events)", max(growth_per_10k, 1e-9),
           "MB", 5.0, False)
    report("calibrator memory growth after warm-up (MB / 10k events)", max(calib_growth, 1e-9),
           "MB", 5.0, False)
    report("calibrator lag after a phase, worst (s)",
           max(max(p["calibrator_lag_s"] for p in phases), 1e-3), "s", 30.0, False)
    same = all(abs(live_alpha[u] - replay_alpha[u]) < 1e-6 for u in live_alpha)
    print(f"{'alphas equal a clean replay (10 users)':58s} {str(same):>10s}")

    print("\n| phase | events | ev/s | calibrator lag s | query ms | event_log RSS MB | "
          "calibrator RSS MB |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for p in phases:
        print(f"| {p['phase']} | {p['events']} | {p['events_per_s']:.0f} | "
              f"{p['calibrator_lag_s']:.1f} | {p['query_ms']:.0f} | "
              f"{p['event_log_rss_mb']:.0f} | {p['calibrator_rss_mb']:.0f} |")
    if args.plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        args.plot.parent.mkdir(parents=True, exist_ok=True)
        x = [sum(p["events"] for p in phases[:i + 1]) / 1000 for i in range(len(phases))]
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
        ax1.plot(x, [p["event_log_rss_mb"] for p in phases], "o-", label="event_log")
        ax1.plot(x, [p["calibrator_rss_mb"] for p in phases], "s-", label="calibrator")
        ax1.set(xlabel="events stored (thousands)", ylabel="resident memory (MB)",
                title="memory", ylim=(0, None))
        ax1.legend()
        ax2.plot(x, rates, "o-", color="tab:green")
        ax2.set(xlabel="events stored (thousands)", ylabel="acknowledged events / s",
                title="event log throughput per phase", ylim=(0, None))
        fig.suptitle(f"soak: {n_episodes} episodes, {total} events; lost {lost}, "
                     f"stored twice {stored - distinct}")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"\nplot: {args.plot}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"phases": phases, "results": results, "lost": lost,
                                         "duplicates": stored - distinct,
                                         "alphas_equal_replay": same}, indent=2))
    tmp.cleanup()
    ok = lost == 0 and stored == distinct and same
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
