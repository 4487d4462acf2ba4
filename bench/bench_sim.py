"""Benchmark of the sim: real-time factor while executing, and perception latency.

    python bench/bench_sim.py [--seeds 5] [--repeats 20] [--bus] [--json results/bench_sim.json]

- **Real-time factor**: simulated seconds per wall second while scripted top-down grasps
  run (each of the four snacks over ``--seeds`` seeds), with the per-episode Rerun
  recording off and on.
- **Perception latency**: ``observe`` of the four snacks, fresh (cameras rendered: the
  first call after the world moved) and cached (the same state asked again), plus the
  gripper and table (the table is ~60k points).
- **Reset latency**: rebuilding the world from a seed.
- ``--bus``: the same observe/execute through a Zenoh router on 127.0.0.1 and the sim
  service in its own process (``python -m services.sim``).

Prints a Markdown table (the one in docs/benchmarks.md) and, with ``--json``, writes the
raw numbers.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from schemas.grasping import top_down_grasp  # noqa: E402
from services.sim.recording import Recordings  # noqa: E402
from services.sim.settings import SimSettings  # noqa: E402
from services.sim.world import SimWorld  # noqa: E402

SNACKS = ("chocolate", "apple", "granola", "pasta")


def pct(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q * (len(values) - 1))))]


def bench_execution(seeds: int, record: bool, data_dir: Path) -> dict:
    recordings = Recordings(data_dir) if record else None
    sim_s = wall_s = cpu_s = 0.0
    ok = 0
    with SimWorld(SimSettings(record=record), recordings=recordings) as world:
        label = f"grasps, recording {'on' if record else 'off'}"
        for seed in tqdm(range(seeds), desc=label, unit="seed"):
            for name in SNACKS:
                world.reset(seed, episode_id=f"ep-bench{seed}{name[:3]}" if record else None)
                obs = world.observe([name]).objects[0]
                start, cpu = time.perf_counter(), time.process_time()
                reply = world.execute(top_down_grasp(obs))
                wall_s += time.perf_counter() - start
                cpu_s += time.process_time() - cpu
                sim_s += reply.sim_seconds
                ok += reply.completed and reply.grasped_object == name and reply.lifted
    return {"grasps": seeds * len(SNACKS), "succeeded": ok, "sim_seconds": sim_s,
            "wall_seconds": wall_s, "real_time_factor": sim_s / wall_s,
            # per CPU second of this process: what the sim does on a core of its own
            "real_time_factor_cpu": sim_s / cpu_s}


def bench_perception(repeats: int) -> dict:
    fresh, cached, everything, resets, fresh_cpu = [], [], [], [], []
    with SimWorld(SimSettings(record=False)) as world:
        for i in tqdm(range(repeats), desc="perception", unit="state"):
            start = time.perf_counter()
            world.reset(i)
            resets.append(time.perf_counter() - start)
            start, cpu = time.perf_counter(), time.process_time()
            world.observe(list(SNACKS))
            fresh.append(time.perf_counter() - start)
            fresh_cpu.append(time.process_time() - cpu)
            start = time.perf_counter()
            world.observe(list(SNACKS))
            cached.append(time.perf_counter() - start)
            world.perception.invalidate()
            start = time.perf_counter()
            world.observe([*SNACKS, "gripper", "table"])
            everything.append(time.perf_counter() - start)
        points = {o.name: o.n_points for o in world.observe([*SNACKS, "table"]).objects}
        cams = f"{len(world.perception.cameras)} x {world.perception.width}x{world.perception.height}"
    return {"cameras": cams, "points": points,
            **{f"{k}_p50_ms": 1000 * statistics.median(v) for k, v in
               (("observe_fresh", fresh), ("observe_cached", cached),
                ("observe_all_fresh", everything), ("reset", resets),
                ("observe_fresh_cpu", fresh_cpu))},
            **{f"{k}_p95_ms": 1000 * pct(v, 0.95) for k, v in
               (("observe_fresh", fresh), ("observe_cached", cached),
                ("observe_all_fresh", everything), ("reset", resets))}}


def bench_bus(repeats: int, data_dir: Path) -> dict:
    import socket

    from schemas.sim import (
        EXECUTE_KEY,
        OBSERVE_KEY,
        RESET_KEY,
        ExecuteReply,
        ExecuteRequest,
        ObserveReply,
        ObserveRequest,
        ResetReply,
        ResetRequest,
    )
    from spine.bus import Bus, open_router
    from spine.settings import CommonSettings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    env = {**os.environ, "STEERPOSER_ZENOH_ROUTER": endpoint,
           "STEERPOSER_DATA_DIR": str(data_dir), "STEERPOSER_SIM_RECORD": "false"}
    os.environ.update({k: env[k] for k in ("STEERPOSER_ZENOH_ROUTER", "STEERPOSER_DATA_DIR")})
    router = open_router(CommonSettings(zenoh_router=endpoint))
    proc = subprocess.Popen([sys.executable, "-m", "services.sim"], env=env,
                            cwd=Path(__file__).resolve().parents[1],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bus = Bus.open("bench", durable=False)
    try:
        if not bus.wait_alive("sim", timeout=60):
            raise RuntimeError("the sim service did not come up")
        fresh, cached, rtf = [], [], []
        for i in tqdm(range(repeats), desc="over the bus", unit="state"):
            bus.request(RESET_KEY, ResetRequest(seed=i), ResetReply)
            start = time.perf_counter()
            seen = bus.request(OBSERVE_KEY, ObserveRequest(names=list(SNACKS)), ObserveReply)
            fresh.append(time.perf_counter() - start)
            start = time.perf_counter()
            bus.request(OBSERVE_KEY, ObserveRequest(names=list(SNACKS)), ObserveReply)
            cached.append(time.perf_counter() - start)
            if i < 5:
                start = time.perf_counter()
                reply = bus.request(EXECUTE_KEY, ExecuteRequest(
                    episode_id=f"ep-bus{i}", waypoints=top_down_grasp(seen.objects[i % 4])),
                    ExecuteReply, timeout=60)
                rtf.append(reply.sim_seconds / (time.perf_counter() - start))
        return {"bus_observe_fresh_p50_ms": 1000 * statistics.median(fresh),
                "bus_observe_cached_p50_ms": 1000 * statistics.median(cached),
                "bus_execute_real_time_factor": statistics.median(rtf)}
    finally:
        bus.close()
        proc.terminate()
        proc.wait(15)
        router.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5, help="seeds of grasps for the RTF")
    ap.add_argument("--repeats", type=int, default=20, help="world states for the latencies")
    ap.add_argument("--bus", action="store_true", help="also measure through the service")
    ap.add_argument("--json", type=Path, help="write the raw numbers here")
    args = ap.parse_args()
    if args.seeds < 1 or args.repeats < 2:
        ap.error("--seeds must be >= 1 and --repeats >= 2")

    with tempfile.TemporaryDirectory() as tmp:
        results = {"off": bench_execution(args.seeds, False, Path(tmp)),
                   "on": bench_execution(args.seeds, True, Path(tmp)),
                   "perception": bench_perception(args.repeats)}
        if args.bus:
            results["bus"] = bench_bus(args.repeats, Path(tmp))

    off, on, p = results["off"], results["on"], results["perception"]
    rows = [
        ("real-time factor, executing grasps (recording off)",
         f"{off['real_time_factor']:.1f}x", f"{off['real_time_factor_cpu']:.1f}x per CPU "
         f"second; {off['sim_seconds']:.0f} sim s in {off['wall_seconds']:.1f} wall s; "
         f"{off['succeeded']}/{off['grasps']} grasps"),
        ("real-time factor, executing grasps (Rerun recording on)",
         f"{on['real_time_factor']:.1f}x", f"{on['real_time_factor_cpu']:.1f}x per CPU "
         f"second; {on['succeeded']}/{on['grasps']} grasps"),
        ("observe 4 snacks, fresh render (p50 / p95)",
         f"{p['observe_fresh_p50_ms']:.0f} / {p['observe_fresh_p95_ms']:.0f} ms",
         f"{p['observe_fresh_cpu_p50_ms']:.0f} ms CPU; {p['cameras']} cameras"),
        ("observe 4 snacks, same state again (p50)", f"{p['observe_cached_p50_ms']:.2f} ms",
         f"{p['observe_fresh_p50_ms'] / max(p['observe_cached_p50_ms'], 1e-6):.0f}x faster"),
        ("observe 4 snacks + gripper + table, fresh (p50)",
         f"{p['observe_all_fresh_p50_ms']:.0f} ms", f"table {p['points']['table']} points"),
        ("reset (rebuild the world from a seed, p50)", f"{p['reset_p50_ms']:.0f} ms", ""),
    ]
    if "bus" in results:
        b = results["bus"]
        rows += [
            ("over the bus: observe 4 snacks, fresh (p50)",
             f"{b['bus_observe_fresh_p50_ms']:.0f} ms", "router + service process"),
            ("over the bus: observe 4 snacks, cached (p50)",
             f"{b['bus_observe_cached_p50_ms']:.1f} ms", "Zenoh + JSON cost"),
            ("over the bus: real-time factor of execute", f"{b['bus_execute_real_time_factor']:.1f}x",
             "recording off"),
        ]
    print("\n| measure | value | notes |\n| --- | --- | --- |")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
