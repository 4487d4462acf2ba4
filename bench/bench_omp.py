"""How torch's OpenMP threads should wait: one steered generate under each setting.

    .venv/bin/python bench/bench_omp.py [--repeats 6] [--tokens 80] [--threads 2]

Each setting runs in its own process (libgomp reads its environment once, when torch
loads it), twice: on a quiet machine, and beside a busy loop that holds one core (another
service, a sim or a second test worker competing for a 2-core machine). Settings:

- ``passive``: ``OMP_WAIT_POLICY=PASSIVE`` (threads sleep at once; the service's default
  before 17 December);
- ``spin=N``: ``GOMP_SPINCOUNT=N`` (spin N times, then sleep); 10,000 is the service's
  default now (``STEERPOSER_LLM_OMP_SPIN_COUNT``);
- ``libgomp default``: neither set (300,000 spins: ~3 ms);
- ``1 thread``: ``STEERPOSER_LLM_THREADS=1`` (no team to wait for).

Prints a Markdown table of medians (s) and each setting's ratio to the service's default.
Greedy generation of ``--tokens`` tokens with the fast decoder and prompt lookup, after
one warm-up; the work is identical in every cell (the same tokens come out).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SETTINGS = [
    ("passive", {"OMP_WAIT_POLICY": "PASSIVE"}),
    ("spin=1,000", {"GOMP_SPINCOUNT": "1000"}),
    ("spin=10,000 (default)", {"GOMP_SPINCOUNT": "10000"}),
    ("spin=50,000", {"GOMP_SPINCOUNT": "50000"}),
    ("libgomp default (300,000)", {}),
    ("1 thread", {"STEERPOSER_LLM_THREADS": "1"}),
]
DEFAULT = "spin=10,000 (default)"

CHILD = r"""
import json, os, sys, tempfile, time
sys.path.insert(0, sys.argv[1])
from pathlib import Path
from services.llm_steer.engine import SteerEngine
from services.llm_steer.settings import LlmSteerSettings
from spine.settings import CommonSettings

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")
cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(Path(sys.argv[1]) / "data" / "models")
engine = SteerEngine(LlmSteerSettings(model_cache_dir=cache),
                     CommonSettings(data_dir=Path(tempfile.mkdtemp())))
prompt = "def add(x):\n    return x + 1\n\ndef sub(y):\n    return y - 1\n\n" * 3 + "def mul(z):\n"
tokens, repeats = int(sys.argv[2]), int(sys.argv[3])
engine.generate([prompt], max_new_tokens=tokens)
times, text = [], None
for _ in range(repeats):
    t = time.perf_counter()
    text = engine.generate([prompt], max_new_tokens=tokens)[0].text
    times.append(time.perf_counter() - t)
print(json.dumps({"times": times, "text": text}))
"""


def run(env_extra: dict[str, str], args) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env.setdefault("STEERPOSER_LLM_THREADS", str(args.threads))
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", CHILD, str(REPO), str(args.tokens), str(args.repeats)],
                         env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--tokens", type=int, default=80)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    try:
        from tqdm import tqdm
    except ImportError:                   # pragma: no cover - tqdm comes with the project
        def tqdm(x, **_):
            return x
    results: dict[tuple[str, str], float] = {}
    texts = set()
    cells = [(load, name, env) for load in ("quiet", "one core busy") for name, env in SETTINGS]
    hog = None
    try:
        for load, name, env in tqdm(cells, desc="settings", unit="process"):
            if load == "one core busy" and hog is None:
                hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            r = run(env, args)
            results[(load, name)] = statistics.median(r["times"])
            texts.add(r["text"])
    finally:
        if hog is not None:
            hog.kill()
    print(f"\n{args.tokens}-token greedy generate, {args.threads} torch threads, median of "
          f"{args.repeats}; load average now {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print("| setting | quiet s | ratio to default | one core busy s | ratio to default |")
    print("|---|---|---|---|---|")
    for name, _ in SETTINGS:
        q, b = results[("quiet", name)], results[("one core busy", name)]
        print(f"| {name} | {q:.3f} | {q / results[('quiet', DEFAULT)]:.2f} | {b:.3f} "
              f"| {b / results[('one core busy', DEFAULT)]:.2f} |")
    print(f"\nthe same text in every cell: {len(texts) == 1}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
