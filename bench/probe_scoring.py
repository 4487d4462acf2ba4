"""Collect the decision's scoring components in every scene with a concept, once, so that
scorings can be compared offline (bench/probe_scoring.py collect / search).

    python bench/probe_scoring.py collect --out results/probe_scoring.json [--orders 3]
    python bench/probe_scoring.py search results/probe_scoring.json

``search`` ranks each scoring by its worst user: the smallest, over the scenes' users
(USERS), of the best share of contexts any one alpha gives that user's option.

``collect`` asks the model, for each scene (snacks/healthiness, safety, eco), each tuning
phrasing and a few of the sim's listing orders: every object's whole-name log-probability
in every cyclic order at alpha -2..2 of the scene's concept (and of a control concept),
plus the content-free baseline. ``search`` recomputes the planner's scoring
(services/planner/decision.py) from these for a grid of weights and prints, per scene,
which option wins at each alpha. Tuning phrasings only: the evaluation's held-out sets
(steerposer.eval.heldout) are not used here.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

ALPHAS = [-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]
TUNING = {
    "snacks": ["grab me a snack", "I'm hungry, bring me something to eat",
               "get me something to eat", "bring me a snack please",
               # a treat, something tasty: words that lean one way before any steering
               "get me a treat", "something tasty, please", "bring me something yummy",
               "I want a little nibble"],
    "safety": ["hand me something to open this parcel",
               "I need to open this package, pass me a tool",
               "give me something to cut the tape on this box",
               "could you get me something to open the parcel with?"],
    "eco": ["throw this bottle away", "get rid of this bottle",
            "please dispose of the empty bottle", "I'm done with this bottle, bin it"],
}
#: A second set, to check a scoring chosen on TUNING (``collect --set validation``).
VALIDATION = {
    "snacks": ["I could use something to eat", "bring over one of the snacks",
               "what should I eat right now? bring it", "fetch me some food"],
    "safety": ["I have a box to open, can you help?", "give me a tool for this parcel's tape",
               "pass me something that opens packages", "get me what I need to open the box"],
    "eco": ["clear this bottle away", "the bottle is empty, get rid of it",
            "dispose of this bottle please", "I don't need this bottle any more"],
}
CONTROL = {"snacks": "eco", "safety": "healthiness", "eco": "healthiness"}


def collect(args) -> int:
    from bench.shared_engine import bench_engine, scene_reset
    from schemas.llm import ChooseBatchRequest, ChooseRow, Steering
    from services.planner.decision import CONTENT_FREE_REQUESTS, rotations, split_template, spoken
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime
    from services.planner.tasks import resolve_task
    from services.sim.scene import listing_order, load_scene

    engine, _ = bench_engine(args.data_dir, "probe-scoring-")
    llm = EngineLanguageModel(engine)
    runtime = LmpRuntime(llm)
    out: dict = {"alphas": ALPHAS, "scenes": {}}
    t0 = time.perf_counter()

    def orders_scores(request, options, template, steerings):
        head, tail = split_template(template, request)
        orders = rotations(options, True, None)
        rows = [ChooseRow(prompt=tail.format(objects=", ".join(map(spoken, o))),
                          options=[" " + spoken(x) for x in o], steering=s)
                for s in steerings for o in orders]
        reply = llm.choose_batch(ChooseBatchRequest(rows=rows, prefix=head))
        back = {" " + spoken(x): x for x in options}
        res = []   # [steering][order] -> {object: logprob_sum}
        for si in range(len(steerings)):
            res.append([{back[sc.option]: sc.logprob_sum
                         for sc in reply.results[si * len(orders) + r].scores}
                        for r in range(len(orders))])
        return orders, res

    for name in args.scenes:
        scene = load_scene(name)
        concept = scene.task.concept if scene.task else "healthiness"
        reply = scene_reset(scene)
        objects = reply.objects
        doc: dict = {"concept": concept, "control": CONTROL[name], "contexts": []}
        plan = None
        if args.set == "snacks-eval":
            # the snacks' evaluation phrasings: the old default's weights were chosen on
            # them (steerposer/eval/heldout.py), so they tune here too; the honest check of
            # the snacks is FRESH_PHRASINGS (bench_decision.py --fresh)
            from steerposer.eval.heldout import EVAL_PHRASINGS
            phrasings = list(EVAL_PHRASINGS) if name == "snacks" else []
        else:
            phrasings = (TUNING if args.set == "tuning" else VALIDATION)[name]
        for phrasing in phrasings:
            for seed in range(args.orders):
                plan = resolve_task(phrasing, reply, listing_order(scene, seed))
                template, _ = runtime.decision_template(plan.movable)
                steer = [Steering(alpha={c: a} if a else {}) for c in (concept, CONTROL[name])
                         for a in ALPHAS]
                orders, res = orders_scores(phrasing, plan.options, template, steer)
                doc["contexts"].append({"phrasing": phrasing, "seed": seed, "orders": orders,
                                        "concept": res[:len(ALPHAS)],
                                        "control": res[len(ALPHAS):]})
                print(f"{name} {phrasing!r} seed {seed}: {time.perf_counter() - t0:.0f} s",
                      flush=True)
        assert plan is not None
        template, _ = runtime.decision_template(plan.movable)
        doc["options"] = plan.options
        doc["value"] = {o.name: o.attributes.get(concept) for o in objects
                        if o.name in plan.options}
        doc["content_free"] = {}
        for q in CONTENT_FREE_REQUESTS:
            orders, res = orders_scores(q, sorted(plan.options), template, [Steering()])
            doc["content_free"][q] = {"orders": orders, "scores": res[0]}
        out["scenes"][name] = doc
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out))
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")
    return 0


#: The users of each scene: the options a scoring must let some alpha pick.
USERS = {"snacks": ("chocolate", "granola", "apple"),
         "safety": ("kitchen_knife", "scissors", "letter_opener"),
         "eco": ("trash_bin", "recycling_bin", "compost_bin")}


def picks(doc: dict, scoring) -> list[list[str]]:
    """Per alpha, the decision of each context under ``scoring`` (a DecisionScoring):
    decision.py's formula on the recorded log-probabilities."""
    options = doc["options"]
    cf = dict.fromkeys(options, 0.0)
    for q in doc["content_free"].values():
        for sc in q["scores"]:
            for o in options:
                cf[o] += sc[o] / len(q["scores"]) / len(doc["content_free"])
    out: list[list[str]] = [[] for _ in ALPHAS]
    zero = ALPHAS.index(0.0)
    for ctx in doc["contexts"]:
        n = len(ctx["orders"])
        count = min(scoring.rotations or n, n)
        starts = sorted({k * n // count for k in range(count)})

        def mean(table, starts=starts):
            return {o: sum(table[r][o] for r in starts) / len(starts) for o in options}
        s0 = mean(ctx["concept"][zero])
        for i in range(len(ALPHAS)):
            s, m = mean(ctx["concept"][i]), mean(ctx["concept"][len(ALPHAS) - 1 - i])
            w = scoring.antisymmetric
            score = {o: (1 - scoring.contrast) * s0[o]
                     + scoring.gain * ((1 - w) * (s[o] - s0[o]) + w * (s[o] - m[o]) / 2)
                     - scoring.calibration * cf[o] for o in options}
            out[i].append(max(options, key=score.__getitem__))
    return out


def reach(scene: str, winners: list[list[str]]) -> dict[str, float]:
    """Per user's option: its best share of the contexts at any one alpha."""
    n = len(winners[0])
    return {o: max(w.count(o) for w in winners) / n for o in USERS[scene]}


def summary(winners: list[list[str]]) -> str:
    cells = []
    for w in winners:
        top = max(set(w), key=w.count)
        cells.append(f"{top[:6]}{w.count(top)}")
    return " ".join(cells)


def search(args) -> int:
    from services.planner.decision import DecisionScoring

    data = json.loads(Path(args.data).read_text())
    grid = [DecisionScoring(contrast=c, calibration=cal, rotations=rot, antisymmetric=w,
                            gain=g)
            for c, cal, rot, w, g in itertools.product(
                [0.0, 0.5, 0.8, 0.9, 0.95], [0.0, 0.3], [2, None], [0.0, 0.5, 0.75, 0.9, 1.0],
                [1.0, 3.0, 10.0])]
    rows = []
    for scoring in grid:
        worst, lines = 1.0, []
        for name, doc in data["scenes"].items():
            w = picks(doc, scoring)
            got = reach(name, w)
            worst = min(worst, *got.values())
            lines.append(f"{name}: " + " ".join(f"{o} {v:.2f}" for o, v in got.items())
                         + f" [{summary(w)}]")
        rows.append((worst, scoring, lines))
    rows.sort(key=lambda r: -r[0])
    for worst, scoring, lines in rows[:args.top]:
        print(f"worst {worst:.2f}: {scoring}")
        for x in lines:
            print("   ", x)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="verb", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--out", type=Path, default=REPO / "results" / "probe_scoring.json")
    c.add_argument("--orders", type=int, default=3)
    c.add_argument("--set", choices=["tuning", "validation", "snacks-eval"], default="tuning")
    c.add_argument("--scenes", nargs="+", default=["snacks", "safety", "eco"])
    c.add_argument("--data-dir", type=Path)
    s = sub.add_parser("search")
    s.add_argument("data", type=Path)
    s.add_argument("--top", type=int, default=12)
    args = ap.parse_args()
    return collect(args) if args.verb == "collect" else search(args)


if __name__ == "__main__":
    sys.exit(main())
