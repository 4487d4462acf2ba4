"""Scripted grasp-and-place in the put-into scene, and scripted grasps in the safety scene.

    python bench/bench_place.py [--seeds 20] [--json results/bench_place.json]

The baseline the put-into task's LMP code has to match, with the sim's own scripted
motions (schemas/grasping.py, the same functions ``steerposer sim grasp --into`` uses):

- **eco** (put-into): per seed, ``top_down_grasp`` of the bottle, then ``place_into``
  one of the three bins (the seed picks which: each bin gets a third of the seeds).
  Success: both trajectories completed, the bottle was grasped and lifted, let go, and
  the sim reports it at rest in that bin (``ExecuteReply.placed_in``).
- **safety** (grasp): per seed, ``top_down_grasp`` of each of the four tools. Success:
  completed, that tool grasped and lifted.

Prints the success ratios and the wall time per attempt; ``--json`` writes the raw rows.
The issue's bar: grasp and place >= 90 % over 20 seeds.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.grasping import place_into, top_down_grasp  # noqa: E402
from services.sim.settings import SimSettings  # noqa: E402
from services.sim.world import SimWorld  # noqa: E402

BINS = ("recycling_bin", "trash_bin", "compost_bin")
TOOLS = ("kitchen_knife", "scissors", "letter_opener", "plastic_spoon")


def place_once(world: SimWorld, seed: int) -> dict:
    """One scripted grasp-and-place of the bottle into the seed's bin."""
    world.reset(seed, "eco")
    target = BINS[seed % len(BINS)]
    bottle, receptacle = world.observe(["bottle", target], max_points=2000).objects
    started = time.perf_counter()
    grasp = world.execute(top_down_grasp(bottle))
    place = world.execute(place_into(receptacle, bottle)) if grasp.completed else None
    ok = bool(grasp.completed and grasp.grasped_object == "bottle" and grasp.lifted
              and place is not None and place.completed and place.placed_in == target)
    return {"seed": seed, "target": target, "ok": ok, "seconds": time.perf_counter() - started,
            "placed_in": place.placed_in if place else None,
            "reason": (place.reason if place else grasp.reason)}


def grasp_once(world: SimWorld, seed: int, tool: str) -> dict:
    world.reset(seed, "safety")
    seen = world.observe([tool], max_points=2000).objects[0]
    started = time.perf_counter()
    reply = world.execute(top_down_grasp(seen))
    ok = bool(reply.completed and reply.grasped_object == tool and reply.lifted)
    return {"seed": seed, "tool": tool, "ok": ok, "seconds": time.perf_counter() - started,
            "reason": reply.reason}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--json", type=Path, help="write the raw rows here")
    args = ap.parse_args()
    with SimWorld(SimSettings(record=False)) as world:
        places = [place_once(world, seed) for seed in range(args.seeds)]
        grasps = [grasp_once(world, seed, tool) for seed in range(args.seeds) for tool in TOOLS]
    print("| task | attempts | success | wall s per attempt (median) |\n|---|---|---|---|")
    for label, rows in (("eco: grasp the bottle, place it into the seed's bin", places),
                        ("safety: grasp each tool", grasps)):
        ok = sum(r["ok"] for r in rows)
        print(f"| {label} | {len(rows)} | {ok}/{len(rows)} = {ok / len(rows):.0%} | "
              f"{statistics.median(r['seconds'] for r in rows):.2f} |")
    for r in places + grasps:
        if not r["ok"]:
            print(f"failed: {r}")
    for target in BINS:
        rows = [r for r in places if r["target"] == target]
        print(f"{target}: {sum(r['ok'] for r in rows)}/{len(rows)}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"places": places, "grasps": grasps}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
