"""Where an evaluation's time goes, from its results folder (no services needed).

    python bench/bench_eval.py results/<timestamp>/ [--json]

Prints per experiment: episodes, wall time, the first (cold) episode against the median
one, how much of the time went to episodes that needed new LMP code (cold: the planner's
LMP cache had no answer yet) and what that means for --runs N. The numbers size
``steerposer eval --quick``: a new (request, decision) pair costs the planner and
composer LMPs once; everything after that is the sim and the decision LMP.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: An episode whose planner time is above this many seconds wrote new LMP code; the
#: others were answered from the planner's LMP cache plus the sim (~2-5 s).
COLD_SECONDS = 12.0


def summarise(rows: list[dict]) -> dict:
    wall = [r["wall_seconds"] for r in rows]
    cold = [r for r in rows if (r["seconds"] or 0) > COLD_SECONDS]
    warm = [r for r in rows if (r["seconds"] or 0) <= COLD_SECONDS and r["seconds"] is not None]
    median = statistics.median(wall) if wall else 0.0
    return {
        "episodes": len(rows),
        "wall_seconds": sum(wall),
        "first_episode_seconds": wall[0] if wall else 0.0,
        "median_episode_seconds": median,
        "first_over_median": (wall[0] / median) if wall and median else None,
        "cold_episodes": len(cold),
        "cold_share_of_time": (sum(r["wall_seconds"] for r in cold) / sum(wall)) if wall else None,
        "warm_median_seconds": statistics.median([r["wall_seconds"] for r in warm]) if warm else None,
        "cold_median_seconds": statistics.median([r["wall_seconds"] for r in cold]) if cold else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    path = args.folder / "runs.parquet"
    if not path.is_file():
        print(f"bench_eval: no runs.parquet in {args.folder}", file=sys.stderr)
        return 2
    rows = pq.read_table(path).to_pylist()
    meta = json.loads((args.folder / "meta.json").read_text())
    out = {"folder": str(args.folder), "command": meta.get("command"),
           "total_wall_seconds": meta.get("wall_seconds"), "machine": meta.get("machine"),
           "experiments": {kind: summarise([r for r in rows if r["experiment"] == kind])
                           for kind in ("sweep", "users") if any(r["experiment"] == kind for r in rows)}}
    episode_seconds = sum(r["wall_seconds"] for r in rows)
    out["overhead_seconds"] = (meta.get("wall_seconds") or 0) - episode_seconds
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{out['command']}  ({out['machine']})")
    print(f"total {out['total_wall_seconds'] / 60:.1f} min, of which episodes "
          f"{episode_seconds / 60:.1f} min and start-up/calibration/report "
          f"{out['overhead_seconds'] / 60:.1f} min")
    for kind, s in out["experiments"].items():
        ratio = f"{s['first_over_median']:.1f}x" if s["first_over_median"] else "n/a"
        print(f"{kind}: {s['episodes']} episodes in {s['wall_seconds'] / 60:.1f} min; first "
              f"{s['first_episode_seconds']:.0f} s vs median {s['median_episode_seconds']:.1f} s "
              f"({ratio}); {s['cold_episodes']} cold episodes (new LMP code) took "
              f"{(s['cold_share_of_time'] or 0):.0%} of the time; warm median "
              f"{s['warm_median_seconds'] or 0:.1f} s, cold median {s['cold_median_seconds'] or 0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
