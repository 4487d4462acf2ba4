"""What a decision curve costs: the calibrator's curve (17 alphas x every order of the
scene's objects, in the planner's pieces of 12 rows) and one decision (every order,
steered, mirrored and unsteered), with llm_steer's row sharing on and off
(``STEERPOSER_LLM_SHARE_ROWS``: rows with the same ids run once below the first steered
block), against one plain ``choose``. In-process, the default model.

    .venv/bin/python bench/bench_choose_rows.py [--repeats 5] [--scene snacks]

Each repeat runs every side once, in turn, on requests it has not seen (so the request's
prefix is never in the prefix cache, as for a new episode's curve); medians are reported,
and the largest difference of a probability between sharing on and off.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.shared_engine import bench_engine, scene_reset  # noqa: E402

#: requests for the bench only (each repeat and side takes the next, so none is cached)
REQUESTS = [f"{verb} {what}" for what in ("for me", "for my break", "for the afternoon",
                                         "before the meeting", "for the road")
            for verb in ("bring something", "get me a bite", "fetch a little thing",
                         "find a treat", "pick one")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scene", default="snacks")
    ap.add_argument("--data-dir", type=Path, help="vectors dir (default: scratch)")
    args = ap.parse_args()

    from schemas.llm import Steering
    from services.calibrator.episode_alpha import DEFAULT_GRID
    from services.planner.decision import DecisionScorer
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime
    from services.planner.service import CURVE_ROWS_PER_REQUEST
    from services.planner.tasks import resolve_task
    from services.sim.scene import listing_order, load_scene

    engine, _ = bench_engine(args.data_dir, "bench_choose_rows_")
    scene = load_scene(args.scene)
    # the snacks have no task block: a grasp decided by healthiness
    concept = scene.task.concept if scene.task is not None else "healthiness"
    task = resolve_task(scene.task.example if scene.task else "bring me a snack",
                        scene_reset(scene), listing_order(scene, 0))
    objects = task.options
    runtime = LmpRuntime(EngineLanguageModel(engine))
    template, _ = runtime.decision_template(task.movable)
    scorer = DecisionScorer(runtime.llm, template, max_rows=CURVE_ROWS_PER_REQUEST)
    requests = iter(REQUESTS * (args.repeats * 6 // len(REQUESTS) + 1))
    times: dict[str, list[float]] = {}
    diff = 0.0

    def timed(name, fn):
        start = time.perf_counter()
        out = fn()
        times.setdefault(name, []).append(time.perf_counter() - start)
        return out

    spoken = [o.replace("_", " ") for o in objects]
    plain_prompt = template.format(request="bring something", objects=", ".join(spoken))
    engine.choose(plain_prompt, [" " + o for o in spoken])             # warm up the shapes
    for _ in range(args.repeats):
        for share in (True, False):
            engine.settings.share_rows = share
            tag = "on" if share else "off"
            request = next(requests)
            curve = timed(f"curve, sharing {tag}",
                          lambda r=request: scorer.curve(r, objects, concept, list(DEFAULT_GRID)))
            engine.settings.share_rows = not share
            other = scorer.curve(request, objects, concept, list(DEFAULT_GRID))
            diff = max(diff, *(abs(a[o] - b[o]) for a, b in zip(curve, other) for o in objects))
            engine.settings.share_rows = share
            request = next(requests)
            timed(f"decision, sharing {tag}",
                  lambda r=request: scorer.decide(r, objects, Steering(alpha={concept: 1.5})))
        timed("plain choose", lambda: engine.choose(plain_prompt, [" " + o for o in spoken]))
    engine.settings.share_rows = True

    plain = statistics.median(times["plain choose"])
    rows = len(DEFAULT_GRID) * len(objects)
    print(f"scene {args.scene}, {len(objects)} objects; curve {rows} rows in pieces of "
          f"{CURVE_ROWS_PER_REQUEST}; medians of {args.repeats}\n")
    print("| | ms | ratio to a plain `choose` |\n|---|---|---|")
    for name, values in times.items():
        med = statistics.median(values)
        print(f"| {name} | {med * 1000:.0f} | {med / plain:.2f} |")
    on, off = (statistics.median(times[f"curve, sharing {t}"]) for t in ("on", "off"))
    print(f"\ncurve, sharing off / on: **{off / on:.2f}x**; largest difference of a "
          f"probability between them: {diff:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
