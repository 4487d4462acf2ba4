"""Does a concept decide the behaviour in the safety and eco scenes? The decision over alpha.

    python bench/bench_scenes.py [--orders 3] [--json results/bench_scenes.json]

For each scene (services/sim/scenes/{snacks,safety,eco}.json), on a few phrasings
of its request and a few of the sim's seed-dependent listing orders, the planner's own
decision (services/planner/decision.py, ``DEFAULT_SCORING``; for eco the put-into prompt,
prompts/decision_put.txt) is asked at alpha in {-2, -1.5, ..., 2} of

- the scene's concept (safety, eco), with the built-in vector as llm_steer trains it from
  ``datasets/concepts/<concept>.json`` on this branch, and
- another concept, as a control (healthiness; eco in the snacks): a vector of another
  concept that moves the pick the same way would say the movement is not the concept's;
- the scene's concept with the scoring before (``SNACKS_SCORING``, tuned on the snacks
  alone), and with raw scores.

It prints, per alpha, how often each option is picked and the mean concept value of the
pick (the scene file's attribute), and the unsteered share of first-listed picks. The
options are the decision's (tasks.resolve_task): the tools that can open the parcel, the
bins. llm_steer's SteerEngine runs in this process (vectors trained in a scratch dir
unless ``--data-dir``). Machine shared: run it alone.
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
from bench.shared_engine import bench_engine, scene_reset  # noqa: E402

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

ALPHAS = [-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]
PHRASINGS = {
    "safety": ["hand me something to open this parcel",
               "I need to open this package, pass me a tool",
               "give me something to cut the tape on this box",
               "could you get me something to open the parcel with?"],
    "snacks": ["grab me a snack", "I'm hungry, bring me something to eat",
               "get me something to eat", "bring me a snack please"],
    "eco": ["throw this bottle away",
            "get rid of this bottle",
            "please dispose of the empty bottle",
            "I'm done with this bottle, bin it"],
}


def main() -> int:
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime
    from services.planner.tasks import resolve_task
    from services.sim.scene import listing_order, load_scene

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--orders", type=int, default=3, help="listing orders (scene seeds) per phrasing")
    ap.add_argument("--scenes", nargs="+", default=["snacks", "safety", "eco"])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--data-dir", type=Path)
    args = ap.parse_args()

    t0 = time.perf_counter()
    engine, data_dir = bench_engine(args.data_dir, "bench-scenes-")
    print(f"model {engine.lm.model_id}; vectors ready after {time.perf_counter() - t0:.0f} s",
          flush=True)
    llm = EngineLanguageModel(engine)
    runtime = LmpRuntime(llm)   # its decision scorer is the planner's (DEFAULT_SCORING)
    results: dict = {"alphas": ALPHAS, "scenes": {}}
    for scene_name in args.scenes:
        scene = load_scene(scene_name)
        # the snacks have no task block: a grasp decided by healthiness
        concept = scene.task.concept if scene.task is not None else "healthiness"
        reply = scene_reset(scene)
        objects = reply.objects
        value = {o.name: o.attributes.get(concept) for o in objects}
        per_scene: dict = {"concept": concept, "vectors": {}}
        from services.planner.decision import (
            DEFAULT_SCORING,
            SNACKS_SCORING,
            DecisionScorer,
            DecisionScoring,
        )
        # the planner's scoring with each vector, the scoring before (tuned on the snacks
        # alone), and the scene's vector without contrast and calibration (what the model
        # itself prefers, steered)
        control = "healthiness" if concept != "healthiness" else "eco"
        variants = [(concept, concept, DEFAULT_SCORING), (control, control, DEFAULT_SCORING),
                    (f"{concept}, snacks-only scoring (before)", concept, SNACKS_SCORING),
                    (f"{concept}, raw scores", concept,
                     DecisionScoring(calibration=0.0, contrast=0.0, rotations=2))]
        for label, vector, scoring in variants:
            scorer = DecisionScorer(llm, runtime.decision_scorer.template, scoring)
            picks = {a: {} for a in ALPHAS}
            mean_p = {a: {} for a in ALPHAS}
            first = contexts = 0
            for phrasing in PHRASINGS[scene_name]:
                for seed in range(args.orders):
                    listed = listing_order(scene, seed)
                    plan = resolve_task(phrasing, reply, listed)
                    template, _ = runtime.decision_template(plan.movable)
                    curve = scorer.curve(phrasing, plan.options, vector, ALPHAS,
                                         template=template if plan.movable else None)
                    contexts += 1
                    for a, probs in zip(ALPHAS, curve):
                        best = max(plan.options, key=lambda o: probs[o])
                        picks[a][best] = picks[a].get(best, 0) + 1
                        for o, p in probs.items():
                            mean_p[a][o] = mean_p[a].get(o, 0.0) + p
                        if a == 0 and best == plan.options[0]:
                            first += 1
            mean = [sum(value[o] * c for o, c in picks[a].items()) / contexts for a in ALPHAS]
            per_scene["vectors"][label] = {"picks": {f"{a:+g}": picks[a] for a in ALPHAS},
                                           "mean_probability": {
                                               f"{a:+g}": {o: p / contexts for o, p in mean_p[a].items()}
                                               for a in ALPHAS},
                                            f"mean_{concept}": mean,
                                            "first_listed_unsteered": first / contexts,
                                            "contexts": contexts}
            print(f"\n{scene_name} (options {plan.options}), steered with {label}: "
                  f"{contexts} decisions per alpha; first-listed at 0: {first / contexts:.0%}")
            print(f"| alpha | mean {concept} of the pick | picks | mean probability |\n"
                  "|---|---|---|---|")
            for a, m in zip(ALPHAS, mean):
                counts = ", ".join(f"{o} {c}" for o, c in sorted(picks[a].items(),
                                                                   key=lambda kv: -kv[1]))
                probs = ", ".join(f"{o} {p / contexts:.2f}" for o, p in
                                  sorted(mean_p[a].items(), key=lambda kv: -value[kv[0]]))
                print(f"| {a:+.1f} | {m:.2f} | {counts} | {probs} |", flush=True)
        results["scenes"][scene_name] = per_scene
    results["seconds"] = time.perf_counter() - t0
    print(f"\n{results['seconds']:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
