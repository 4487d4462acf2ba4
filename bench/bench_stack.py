"""A warm episode on the real stack: `steerposer up`, then `steerposer ask` N times.

    .venv/bin/python bench/bench_stack.py [--asks 5] [--gap 6] [--env K=V ...]
        [--data-dir DIR] [--instruction "grab me a snack"]

Every service runs as its own process, as a user starts them. The planner's saved
programs are off (``STEERPOSER_PLANNER_LMP_CACHE=false``), so every episode writes its
code afresh, as a new request does. The first ask is cold (prefix cache empty); the
others are warm. ``--gap`` seconds pass between asks so the calibrator's decision curve
of one episode does not run into the next. ``--env`` adds a variable for every service
(e.g. ``STEERPOSER_LLM_OMP_SPIN_COUNT=0``). Prints each episode's seconds (the planner's
``EpisodeClosed.seconds``) and the median of the warm ones. ``--cpu`` also prints,
per ask, the CPU seconds each process of the stack spent during it (from /proc).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def stack_cpu(pgid: int) -> dict[str, float]:
    """CPU seconds (user + system) of every process in the stack's group, by name."""
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            stat = (proc / "stat").read_text()
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[2]) != pgid:      # fields[2] is the process group
            continue
        name = next((w for w in cmd.split() if w.startswith("services.")), cmd[-40:])
        out[f"{name} [{proc.name}]"] = (int(fields[11]) + int(fields[12])) / tick
    return out


def asks(up: subprocess.Popen, data: Path, env: dict[str, str], args) -> list[float]:
    """Wait for the stack, then ask ``args.asks`` times; each episode's seconds."""
    deadline = time.monotonic() + 600     # a first start trains the built-in vectors
    while time.monotonic() < deadline:
        text = (data / "up.log").read_text(errors="replace")
        if "calibrator ready" in text and "ready (steering" in text:
            break
        if up.poll() is not None:
            raise SystemExit(f"steerposer up exited; see {data / 'up.log'}")
        time.sleep(1)
    else:
        raise SystemExit(f"the stack did not come up in 10 min; see {data / 'up.log'}")
    time.sleep(3)
    seconds = []
    for k in range(args.asks):
        before, wall = stack_cpu(up.pid), time.monotonic()
        out = subprocess.run([str(BIN / "steerposer"), "ask", "--user", "bench", "--json",
                              args.instruction], env=env, capture_output=True, text=True,
                             timeout=300)
        if out.returncode != 0:
            raise SystemExit(f"ask failed: {out.stderr.strip()[-500:]}")
        closed = json.loads(out.stdout)
        seconds.append(float(closed["seconds"]))
        print(f"ask {k + 1}: {closed['seconds']:.2f} s, {closed.get('chosen_object')}, "
              f"success {closed.get('success')}", flush=True)
        if args.cpu:
            wall = time.monotonic() - wall
            after = stack_cpu(up.pid)
            spent = {n: after[n] - before.get(n, 0.0) for n in after}
            print(f"  cpu during the ask ({wall:.2f} s wall): " + ", ".join(
                f"{n} {t:.2f}" for n, t in sorted(spent.items(), key=lambda x: -x[1])
                if t >= 0.01), flush=True)
        time.sleep(args.gap)
    return seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--asks", type=int, default=5)
    ap.add_argument("--gap", type=float, default=6.0)
    ap.add_argument("--env", action="append", default=[], metavar="K=V")
    ap.add_argument("--data-dir", default=None, help="default: a new temporary folder")
    ap.add_argument("--instruction", default="grab me a snack")
    ap.add_argument("--cpu", action="store_true", help="CPU seconds per process per ask")
    args = ap.parse_args()
    data = Path(args.data_dir or tempfile.mkdtemp(prefix="bench_stack_"))
    data.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "STEERPOSER_DATA_DIR": str(data),
           "STEERPOSER_PLANNER_LMP_CACHE": "false"}
    env.setdefault("STEERPOSER_LLM_MODEL_CACHE_DIR", str(REPO / "data" / "models"))
    for kv in args.env:
        key, _, value = kv.partition("=")
        env[key] = value
    with open(data / "up.log", "w") as log:
        up = subprocess.Popen([str(BIN / "steerposer"), "up"], env=env, stdout=log,
                              stderr=subprocess.STDOUT, start_new_session=True)
        try:
            seconds = asks(up, data, env, args)
        finally:
            os.killpg(up.pid, signal.SIGINT)
            try:
                up.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
    warm = seconds[1:]
    if warm:
        print(f"warm episodes: median {statistics.median(warm):.2f} s, "
              f"min {min(warm):.2f}, max {max(warm):.2f} (cold {seconds[0]:.2f} s); "
              f"load average {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
