"""A fleet on one machine (issue 17): episodes per minute with 1, 2 and 4 robots, and the
bus and log with 4 robots publishing.

    python bench/bench_fleet.py [--quick] [--seconds 60]

Starts its own stack on a free loopback port in a fresh data dir (the model cache is
reused): a router, event_log, llm_steer on the default model, and 4 robots (a PyBullet
sim and a planner each, ids r1..r4). Each robot's first episode writes its LMP code
(not timed); then for 1, 2 and 4 robots at once, every robot runs episodes back to back
("grab me a snack", its own scene seed and alpha, so the decision rows differ in alpha)
for ``--seconds``. Printed: episodes per minute per phase and the ratios to 1 robot, and
how many choose requests llm_steer merged (batches, largest). A last phase repeats 4
robots with the batching off (``STEERPOSER_LLM_BATCH_ROWS=1``, llm_steer restarted) to
show what the batching brings.

Then 4 producer processes, one per robot id, each publish ``--events`` episode events
(TaskRequested, TrajectoryPlanned, OutcomeRecorded, EpisodeClosed with its robot id)
as fast as the outbox lets them; the log must hold every acknowledged id once: events
lost and stored twice are printed (both must be 0), per robot, with the rate.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ROBOTS = ["r1", "r2", "r3", "r4"]
ALPHAS = {"r1": 1.5, "r2": -1.0, "r3": 0.5, "r4": -0.5}
SEEDS = {"r1": 3, "r2": 5, "r3": 7, "r4": 11}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    def __init__(self, data: Path, log_dir: Path):
        self.data, self.log_dir = data, log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, env: dict[str, str] | None = None) -> None:
        out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 (open while it runs)
        self.procs[name] = subprocess.Popen([sys.executable, "-m", module],
                                            env={**os.environ, **(env or {})}, cwd=REPO,
                                            stdout=out, stderr=subprocess.STDOUT)

    def stop(self, name: str) -> None:
        proc = self.procs.pop(name)
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            with contextlib.suppress(Exception):
                self.stop(name)


def wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f"bench_fleet: {what} after {timeout:.0f} s")
        time.sleep(0.5)


def run_episodes(bus, robots: list[str], seconds: float, tag: str) -> list:
    """Every robot in ``robots`` runs episodes back to back for ``seconds``; the closed
    episodes (EpisodeClosed) in that window."""
    import queue

    from schemas.events import EpisodeClosed, TaskRequested

    closed: dict[str, queue.Queue] = {}
    lock = threading.Lock()

    def on_closed(event) -> None:
        with lock:
            q = closed.get(event.episode_id)
        if q is not None:
            q.put(event)

    bus.subscribe([EpisodeClosed], on_closed)
    time.sleep(0.3)
    done: list = []
    stop_at = time.monotonic() + seconds

    def robot_loop(robot: str) -> None:
        k = 0
        while time.monotonic() < stop_at:
            task = TaskRequested(source="bench", user_id=f"fleet-{robot}", robot_id=robot,
                                 instruction="grab me a snack", scene_seed=SEEDS[robot],
                                 alpha_override={"healthiness": ALPHAS[robot]},
                                 episode_id=f"ep-{tag}-{robot}-{k}")
            q: queue.Queue = queue.Queue()
            with lock:
                closed[task.episode_id] = q
            bus.publish(task)
            event = q.get(timeout=900)
            if time.monotonic() <= stop_at:
                done.append(event)
            k += 1

    threads = [threading.Thread(target=robot_loop, args=(r,)) for r in robots]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return done


def produce(robot: str, n: int, acked_file: str) -> int:
    """One robot's producer: n episode events, acknowledged ids appended to ``acked_file``."""
    from schemas.events import EpisodeClosed, OutcomeRecorded, TaskRequested, TrajectoryPlanned, Waypoint
    from spine.bus import Bus

    bus = Bus.open(f"bench-{robot}")
    out = open(acked_file, "a")  # noqa: SIM115
    lock = threading.Lock()

    def on_ack(ids: list[str]) -> None:
        with lock:
            out.write("".join(i + "\n" for i in ids))
            out.flush()

    bus.on_ack = on_ack
    for k in range(n // 4):
        ep = f"ep-{robot}-{k}"
        for event in (
                TaskRequested(source="bench", episode_id=ep, user_id="u", robot_id=robot,
                              instruction="grab me a snack"),
                TrajectoryPlanned(source="bench", episode_id=ep, robot_id=robot,
                                  waypoints=[Waypoint(position=(0.5, 0.0, 0.2))]),
                OutcomeRecorded(source="bench", episode_id=ep, robot_id=robot, completed=True,
                                grasped_object="apple", lifted=True),
                EpisodeClosed(source="bench", episode_id=ep, user_id="u", robot_id=robot,
                              instruction="grab me a snack", success=True)):
            bus.publish(event)
    ok = bus.flush(timeout=300)
    bus.close()
    out.close()
    return 0 if ok else 3


def bus_and_log(bus, stack: Stack, events: int, tmp: Path) -> dict:
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest

    files = {r: tmp / f"acked-{r}.txt" for r in ROBOTS}
    t0 = time.monotonic()
    producers = [subprocess.Popen([sys.executable, __file__, "--produce", r, str(events),
                                   str(files[r])], cwd=REPO, env=os.environ.copy())
                 for r in ROBOTS]
    codes = [p.wait(900) for p in producers]
    seconds = time.monotonic() - t0
    acked = {r: set(files[r].read_text().split()) for r in ROBOTS}
    out = {"seconds": round(seconds, 1), "exit_codes": codes, "per_robot": {}}
    for r in ROBOTS:
        rows = bus.request(QUERY_KEY, QueryRequest(sql=(
            "select event_id, count(*) from events where source = 'bench' and "
            f"payload->>'$.robot_id' = '{r}' and episode_id like 'ep-{r}-%' group by 1"),
            max_rows=1_000_000), QueryReply, timeout=120).rows
        stored = {row[0]: row[1] for row in rows}
        out["per_robot"][r] = {"published": events // 4 * 4, "acked": len(acked[r]),
                               "lost": len(acked[r] - set(stored)),
                               "stored_twice": sum(1 for c in stored.values() if c > 1),
                               "stored": len(stored)}
    total = sum(v["stored"] for v in out["per_robot"].values())
    out["events_per_second"] = round(total / seconds, 0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="20 s phases, 2,000 events a robot")
    ap.add_argument("--seconds", type=float, default=None, help="length of each phase")
    ap.add_argument("--events", type=int, default=None, help="events per producing robot")
    ap.add_argument("--no-unbatched", action="store_true",
                    help="skip the 4-robot phase with the batching off")
    ap.add_argument("--produce", nargs=3, metavar=("ROBOT", "N", "ACKED_FILE"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.produce:
        return produce(args.produce[0], int(args.produce[1]), args.produce[2])
    seconds = args.seconds or (20.0 if args.quick else 60.0)
    events = args.events or (2_000 if args.quick else 10_000)

    tmp = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    data = tmp / "data"
    data.mkdir()
    models = Path(os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or REPO / "data" / "models")
    os.environ.update({
        "STEERPOSER_DATA_DIR": str(data),
        "STEERPOSER_ZENOH_ROUTER": f"tcp/127.0.0.1:{free_port()}",
        "STEERPOSER_LLM_MODEL_CACHE_DIR": str(models),
        "STEERPOSER_LLM_TRAIN_ON_START": "false",
        "STEERPOSER_PLANNER_RECORD": "false", "STEERPOSER_SIM_RECORD": "false",
        "RERUN_TELEMETRY_ENABLED": "false"})
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest
    from spine.bus import Bus

    stack = Stack(data, tmp)
    results: dict = {"seconds_per_phase": seconds, "load_before": os.getloadavg()}
    try:
        stack.start("router", "spine.router")
        time.sleep(1.0)
        stack.start("event_log", "event_log")
        stack.start("llm_steer", "services.llm_steer")
        for r in ROBOTS:
            env = {"STEERPOSER_ROBOT_ID": r}
            stack.start(f"sim-{r}", "services.sim", env)
            stack.start(f"planner-{r}", "services.planner", env)
        bus = Bus.open("bench")
        wait(lambda: {"event_log", "llm_steer"} <= set(bus.alive_services())
             and all(bus.robots().get(r) == {"sim", "planner"} for r in ROBOTS), 900,
             "the stack did not come up")
        t = time.monotonic()
        bus.request(KEY_VECTORS, VectorsRequest(action="train_builtin", concept="healthiness"),
                    VectorsReply, timeout=900)
        print(f"bench_fleet: stack up, healthiness vector trained in "
              f"{time.monotonic() - t:.0f} s", flush=True)
        t = time.monotonic()
        run_episodes(bus, ROBOTS, 0.1, "warm")     # each robot's first episode: its LMP code
        print(f"bench_fleet: warm-up (each robot writes its LMP code) {time.monotonic() - t:.0f} s",
              flush=True)

        def phase(n: int, label: str) -> dict:
            done = run_episodes(bus, ROBOTS[:n], seconds, f"{label.strip()}{n}")
            ok = sum(1 for e in done if e.success)
            per_min = 60.0 * len(done) / seconds
            print(f"bench_fleet: {label or ''}{n} robot(s): {len(done)} episodes in {seconds:.0f} s "
                  f"= {per_min:.1f}/min ({ok} succeeded)", flush=True)
            return {"robots": n, "episodes": len(done), "succeeded": ok,
                    "per_minute": round(per_min, 1),
                    "median_seconds": round(sorted(e.seconds for e in done)[len(done) // 2], 2)
                    if done else None}

        phases = [phase(n, "") for n in (1, 2, 4)]
        results["phases"] = phases
        base = phases[0]["per_minute"] or float("nan")
        results["ratio_2_vs_1"] = round(phases[1]["per_minute"] / base, 2)
        results["ratio_4_vs_1"] = round(phases[2]["per_minute"] / base, 2)
        if not args.no_unbatched:
            stack.stop("llm_steer")
            # llm_steer says on stop how many choose requests it merged into how many batches
            merged = [line for line in (tmp / "llm_steer.log").read_text(errors="replace")
                      .splitlines() if "choose requests:" in line]
            results["batching"] = merged[-1].split("INFO", 1)[-1].strip() if merged else None
            print(f"bench_fleet: llm_steer {results['batching']}", flush=True)
            os.environ["STEERPOSER_LLM_BATCH_ROWS"] = "1"
            stack.start("llm_steer", "services.llm_steer")
            del os.environ["STEERPOSER_LLM_BATCH_ROWS"]
            wait(lambda: "llm_steer" in bus.alive_services(), 600, "llm_steer did not restart")
            unbatched = phase(4, "unbatched ")
            results["unbatched_4"] = unbatched
            results["ratio_4_batched_vs_unbatched"] = round(
                phases[2]["per_minute"] / (unbatched["per_minute"] or float("nan")), 2)
        print(f"bench_fleet: episodes/min 2 vs 1 robot {results['ratio_2_vs_1']}x, "
              f"4 vs 1 {results['ratio_4_vs_1']}x (target >= 1.5x)"
              + (f"; 4 robots batched vs unbatched {results['ratio_4_batched_vs_unbatched']}x"
                 if "unbatched_4" in results else ""), flush=True)

        log = bus_and_log(bus, stack, events, tmp)
        results["bus_and_log"] = log
        lost = sum(v["lost"] for v in log["per_robot"].values())
        twice = sum(v["stored_twice"] for v in log["per_robot"].values())
        print(f"bench_fleet: 4 robots publishing {events} events each: {lost} lost, {twice} "
              f"stored twice, {log['events_per_second']:.0f} events/s "
              f"({log['seconds']} s; producers exited {log['exit_codes']})", flush=True)
        results["load_after"] = os.getloadavg()
        print(json.dumps(results, indent=1))
        bus.close()
        return 0 if lost == 0 and twice == 0 else 1
    finally:
        stack.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
