"""The preference loop, replayed offline: what another alpha grid would give the loop's
users, without running the sim.

    python bench/probe_loop.py collect --out results/probe_loop.json
    python bench/probe_loop.py simulate results/probe_loop.json

``collect`` asks the real decision (the planner's DecisionScorer on the default model)
for its curve at every alpha of the calibrator's grid (episode_alpha.DEFAULT_GRID), for
exactly the requests and scene listings the loop experiment uses (loop.loop_inputs: its
held-out phrasings, its seeds), and for each concept's reference request (the text
users' scale). ``simulate`` then plays each loop user as the loop does: ask at the
current alpha (the decision is the curve's pick there), rate like/dislike, the
calibrator's search (episode_alpha.search_alpha) gives the next alpha; after ``train``
rated asks, count the favourite in the next ``test``. It does so on the grid and on
every other point of it (steps of 0.5), side by side. What it leaves out is execution
(100 % in the evaluations).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

def collect(args) -> int:
    from bench.shared_engine import bench_engine, scene_reset
    from services.calibrator.episode_alpha import DEFAULT_GRID
    from services.calibrator.reference import load_references
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime
    from services.planner.tasks import resolve_task
    from services.sim.scene import listing_order, load_scene
    from steerposer.eval.loop import loop_inputs

    engine, _ = bench_engine(args.data_dir, "probe-loop-")
    runtime = LmpRuntime(EngineLanguageModel(engine))
    scorer = runtime.decision_scorer
    refs, _ = load_references()
    alphas = list(DEFAULT_GRID)
    out: dict = {"alphas": alphas, "scenes": {}, "references": {}}
    t0 = time.perf_counter()
    for name in args.scenes:
        scene = load_scene(name)
        concept = scene.task.concept if scene.task else "healthiness"
        reply = scene_reset(scene)
        steps = []
        for k, (_, phrasing, seed) in enumerate(loop_inputs(name, args.seed,
                                                            args.train + args.test)):
            plan = resolve_task(phrasing, reply, listing_order(scene, seed))
            template, _ = runtime.decision_template(plan.movable)
            curve = scorer.curve(phrasing, list(plan.options), concept, alphas, template=template)
            steps.append({"phrasing": phrasing, "seed": seed, "objects": list(plan.options),
                          "curve": curve})
            print(f"{name} step {k}: {time.perf_counter() - t0:.0f} s", flush=True)
        out["scenes"][name] = {"concept": concept, "steps": steps}
        ref = refs.get(concept)
        if ref is not None:
            plan = resolve_task(ref.instruction, reply, list(ref.levels))
            template, _ = runtime.decision_template(plan.movable)
            out["references"][concept] = {
                "levels": ref.levels, "objects": list(ref.levels),
                "curve": scorer.curve(ref.instruction, list(ref.levels), concept, alphas,
                                      template=template)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out))
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")
    return 0


def _pick(probs: dict[str, float], objects: list[str]) -> str:
    return max(objects, key=lambda o: probs[o])   # ties: the first listed, as decide()


def simulate_user(steps, alphas, grid, favourite, train, test) -> tuple[int, list]:
    from services.calibrator.episode_alpha import RatedEpisode, search_alpha

    index = [alphas.index(a) for a in grid]
    alpha, rated, trace = 0.0, [], []
    hits = 0
    for k, step in enumerate(steps[:train + test]):
        probs = step["curve"][alphas.index(alpha)]
        chosen = _pick(dict(zip(step["objects"], [probs[o] for o in step["objects"]])),
                       step["objects"])
        trace.append((round(alpha, 2), chosen))
        if k < train:
            rated.append(RatedEpisode(f"e{k}", chosen, 1.0 if chosen == favourite else -1.0,
                                      tuple(grid), tuple(step["curve"][i] for i in index)))
            found = search_alpha(rated)
            alpha = found.alpha if found is not None else alpha
        elif chosen == favourite:
            hits += 1
    return hits, trace


def simulate(args) -> int:
    from services.calibrator.reference import Reference
    from steerposer.eval.loop import LOOP_TASTES

    data = json.loads(Path(args.data).read_text())
    alphas = data["alphas"]
    grids = {"0.5": [a for a in alphas if round(a * 2) == a * 2], "0.25": alphas}
    for name, doc in data["scenes"].items():
        print(f"## {name} ({doc['concept']})")
        for favourite in LOOP_TASTES[name]:
            cells = []
            for gname, grid in grids.items():
                hits, trace = simulate_user(doc["steps"], alphas, grid, favourite,
                                            args.train, args.test)
                cells.append(f"grid {gname}: {hits}/{args.test}")
                if args.verbose:
                    print("   ", gname, trace)
            print(f"  {favourite:14s} " + "  ".join(cells))
        # every step's pick per alpha: where the bands are
        for step in doc["steps"][:args.train + args.test]:
            row = [_pick(p, step["objects"])[:5] for p in step["curve"]]
            print(f"    {step['phrasing'][:38]:38s} " + " ".join(row))
    for concept, ref in data["references"].items():
        row = [_pick(p, ref["objects"]) for p in ref["curve"]]
        print(f"reference {concept}: " + " ".join(f"{a:+.2f}:{r[:5]}" for a, r in zip(alphas, row)))
        for gname, grid in grids.items():
            picked = {row[alphas.index(a)] for a in grid}
            r = Reference(concept, "", ref["levels"], "")
            print(f"   grid {gname}: picked {sorted(picked)}; level 0.89 -> "
                  f"{r.nearest(0.89, among=picked)}, 0.7 -> {r.nearest(0.7, among=picked)}, "
                  f"0.5 -> {r.nearest(0.5, among=picked)}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="verb", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--out", type=Path, default=REPO / "results" / "probe_loop.json")
    c.add_argument("--scenes", nargs="+", default=["snacks", "safety", "eco"])
    c.add_argument("--data-dir", type=Path)
    s = sub.add_parser("simulate")
    s.add_argument("data", type=Path)
    s.add_argument("--verbose", action="store_true")
    for p in (c, s):
        p.add_argument("--train", type=int, default=5)
        p.add_argument("--test", type=int, default=10)
        p.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    return collect(args) if args.verb == "collect" else simulate(args)


if __name__ == "__main__":
    sys.exit(main())
