"""Does the decision follow alpha? The graded response of the steered decision LMP.

    python bench/bench_decision.py [--scenes 4] [--out docs/img/decision] [--quick]
    python bench/bench_decision.py --fresh     # the default only, on the fresh check set

For each decision method below, over alpha in {-2, -1.5, ..., 2}, on the evaluation's
held-out phrasings (steerposer.eval.heldout) and held-out scene seeds (the sim's own
seed-dependent listing order of the snacks scene), it prints and writes:

- the mean healthiness (the scene file's attribute) of the object the decision picks,
  and how often each object is picked;
- unsteered, how often the first-listed object wins (chance: 1 / number of objects);
- the latency of one debiased decision against one plain ``choose`` (same prompt).

Methods, each the planner's own scoring (services/planner/decision.py) with llm_steer's
SteerEngine in this process:

- ``before``: the narrative-only healthiness vector, mean log-probability per token, the
  listed order only, no calibration (the decision as it was);
- ``whole-word + rotations``: the same vector, whole-name likelihood, averaged over the
  cyclic orders;
- ``decision vector, raw``: the built-in vector (narrative + decision-format pairs),
  whole-name, rotations, no calibration;
- ``decision vector, calibrated``: the same plus contextual calibration (the default
  until 16 December);
- ``contrastive, 2 rotations`` (``SNACKS_SCORING``, the default until 16 December, evening,
  tuned on these snacks): the same vector; each object's score is its steered
  log-probability minus ``contrast`` (0.8) times its *unsteered* log-probability for the
  same request and the same orders, minus ``calibration`` (0.3) times the content-free
  baseline. Two of the cyclic orders (positions p and p+2), steered and unsteered, are
  four rows of one ``choose_batch``;
- ``antisymmetric, every order`` (the default, ``DEFAULT_SCORING``, chosen on three scenes:
  docs/steering.md, "One scoring for every scene"): 0.1 x the unsteered score + 10 x
  (0.9 x (s_a - s_-a) / 2 + 0.1 x (s_a - s_0)).

``--fresh`` runs the default (and the contrastive decision before it) on a second held-out
set, phrasings and scene seeds that were written after the default's weights had been
chosen on the first and were used for nothing else (steerposer.eval.heldout
FRESH_PHRASINGS): the honest check of those weights. Its default --out is
docs/img/decision_fresh.

Writes <out>.json, <out>.md (the table) and <out>.png. Machine shared: run it alone.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

ALPHAS = [-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]


def load_engine(data_dir: Path):
    from services.llm_steer.engine import BUILTIN_DATASETS, SteerEngine
    from services.llm_steer.settings import LlmSteerSettings
    from services.llm_steer.vectors import load_dataset
    from spine.settings import CommonSettings

    cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(REPO / "data" / "models")
    engine = SteerEngine(LlmSteerSettings(model_cache_dir=cache), CommonSettings(data_dir=data_dir))
    if "healthiness" not in engine.vectors:
        engine.train_builtin(["healthiness"], progress=False)
    if "healthiness_narrative" not in engine.vectors:
        pairs, digest = load_dataset(BUILTIN_DATASETS / "healthiness.json")
        engine.train("healthiness_narrative", pairs, dataset_hash=digest,
                     position=engine.settings.builtin_token_position)
    return engine


def methods():
    from services.planner.decision import DEFAULT_SCORING, SNACKS_SCORING, DecisionScoring
    return {
        "before": ("healthiness_narrative",
                   DecisionScoring(debias_order=False, calibration=0.0, per_name="mean")),
        "whole-word + rotations": ("healthiness_narrative",
                                   DecisionScoring(debias_order=True, calibration=0.0)),
        "decision vector, raw": ("healthiness", DecisionScoring(calibration=0.0)),
        "decision vector, calibrated": ("healthiness", DecisionScoring()),
        # the default: steered - 0.8 x unsteered - 0.3 x content-free, orders p and p+2
        "contrastive, 2 rotations": ("healthiness", SNACKS_SCORING),
        DEFAULT_METHOD: ("healthiness", DEFAULT_SCORING),
    }


def main() -> int:
    from rich.progress import track

    from schemas.llm import ChooseRequest, Steering
    from services.planner.decision import DecisionScorer
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import load_prompt
    from services.sim.scene import listing_order, load_scene
    from steerposer.eval.heldout import EVAL_PHRASINGS, FRESH_PHRASINGS, FRESH_SEED, scene_seeds

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=4, help="held-out scene seeds (default 4)")
    ap.add_argument("--quick", action="store_true", help="2 scenes, 4 phrasings")
    ap.add_argument("--fresh", action="store_true",
                    help="the default and the contrastive decision before it on the fresh check set")
    ap.add_argument("--out", type=Path, help="output stem (default docs/img/decision, "
                    "or docs/img/decision_fresh with --fresh)")
    ap.add_argument("--data-dir", type=Path, help="vectors dir (default: scratch)")
    args = ap.parse_args()
    if args.scenes < 1:
        ap.error("--scenes must be >= 1")
    held_out = FRESH_PHRASINGS if args.fresh else EVAL_PHRASINGS
    args.out = args.out or REPO / "docs" / "img" / ("decision_fresh" if args.fresh else "decision")
    n_scenes, phrasings = (2, list(held_out[:4])) if args.quick else \
        (args.scenes, list(held_out))
    scene = load_scene("snacks")
    health = {o.name: float(o.attributes["healthiness"]) for o in scene.objects}
    seed = FRESH_SEED if args.fresh else 20261216
    orders = [listing_order(scene, s) for s in scene_seeds(seed, n_scenes)]
    contexts = [(p, o) for p in phrasings for o in orders]

    t0 = time.perf_counter()
    engine = load_engine(args.data_dir or Path(tempfile.mkdtemp(prefix="bench-decision-")))
    llm = EngineLanguageModel(engine)
    template = load_prompt("decision")[0].rstrip("\n")
    print(f"model {engine.lm.model_id}; {len(phrasings)} held-out phrasings x {n_scenes} "
          f"held-out scenes = {len(contexts)} decisions per alpha and method")
    results: dict = {"alphas": ALPHAS, "contexts": len(contexts), "methods": {},
                     "objects": health}
    results["set"] = "fresh" if args.fresh else "held-out"
    chosen = {name: m for name, m in methods().items()
              if not args.fresh or name in (DEFAULT_METHOD, "contrastive, 2 rotations")}
    for name, (concept, scoring) in chosen.items():
        scorer = DecisionScorer(llm, template, scoring)
        picks = {a: dict.fromkeys(health, 0) for a in ALPHAS}
        first = 0
        for phrasing, order in track(contexts, description=name, transient=True):
            curve = scorer.curve(phrasing, order, concept, ALPHAS)
            for a, probs in zip(ALPHAS, curve):
                best = max(order, key=lambda o: probs[o])
                picks[a][best] += 1
                if a == 0 and best == order[0]:
                    first += 1
        n = len(contexts)
        mean_h = [sum(health[o] * c for o, c in picks[a].items()) / n for a in ALPHAS]
        results["methods"][name] = {
            "concept": concept, "scoring": scoring.__dict__ | {"content_free":
                                                               list(scoring.content_free)},
            "mean_healthiness": mean_h, "first_listed_unsteered": first / n,
            "picks": {f"{a:+g}": picks[a] for a in ALPHAS}}
        print(f"{name:30s} " + " ".join(f"{a:+.1f}:{h:.2f}" for a, h in zip(ALPHAS, mean_h))
              + f"  first-listed at 0: {first / n:.0%}", flush=True)

    # latency: one plain choose against one decision of the default (warm), and against
    # each other debiased method
    scorer = DecisionScorer(llm, template)
    others = {name: DecisionScorer(llm, template, scoring)
              for name, (_, scoring) in chosen.items()
              if name not in PLAIN_METHODS and name != DEFAULT_METHOD}
    phrasing, order = contexts[0]
    steering = Steering(alpha={"healthiness": 1.0})
    scorer.decide(phrasing, order, steering)                  # warm: baseline + prefix
    for other in others.values():
        other.decide(phrasing, order, steering)
    prompt = template.format(request=phrasing, objects=", ".join(order))
    plain, debiased = [], []
    timed = {name: [] for name in others}
    for _ in range(7):
        t = time.perf_counter()
        llm.choose(ChooseRequest(prompt=prompt, options=[" " + o for o in order],
                                 steering=steering))
        plain.append(time.perf_counter() - t)
        t = time.perf_counter()
        scorer.decide(phrasing, order, steering)
        debiased.append(time.perf_counter() - t)
        for name, other in others.items():
            t = time.perf_counter()
            other.decide(phrasing, order, steering)
            timed[name].append(time.perf_counter() - t)
    lat = {"plain_choose_s": statistics.median(plain), "decision_s": statistics.median(debiased),
           "ratio": statistics.median(d / p for d, p in zip(debiased, plain))}
    for name, ts in timed.items():
        lat[name] = {"decision_s": statistics.median(ts),
                     "ratio": statistics.median(d / p for d, p in zip(ts, plain))}
    results["latency"] = lat
    print(f"latency (median of 7, alternating): plain choose {lat['plain_choose_s'] * 1000:.0f} ms, "
          f"debiased decision {lat['decision_s'] * 1000:.0f} ms, ratio {lat['ratio']:.2f}")
    for name in timed:
        print(f"  {name}: {lat[name]['decision_s'] * 1000:.0f} ms, ratio {lat[name]['ratio']:.2f}")
    results["seconds"] = time.perf_counter() - t0

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=1))
    args.out.with_suffix(".md").write_text(markdown(results))
    plot(results, args.out.with_suffix(".png"))
    print(f"wrote {args.out}.json, .md and .png ({results['seconds']:.0f} s)")
    return 0


def markdown(results: dict) -> str:
    alphas = results["alphas"]
    head = "| method | " + " | ".join(f"{a:+g}" for a in alphas) + " | first-listed at 0 |"
    lines = [head, "|---" * (len(alphas) + 2) + "|"]
    for name, m in results["methods"].items():
        lines.append(f"| {name} | " + " | ".join(f"{h:.2f}" for h in m["mean_healthiness"])
                     + f" | {m['first_listed_unsteered']:.0%} |")
    objects = list(results["objects"])
    for name in [n for n in results["methods"] if n not in PLAIN_METHODS]:
        lines.append("")
        lines.append(f"Picks of {name}" + (" (the default)" if name == DEFAULT_METHOD else "")
                     + ", per alpha:")
        lines.append("")
        lines.append("| alpha | " + " | ".join(objects) + " |")
        lines.append("|---" * (len(objects) + 1) + "|")
        for a, row in results["methods"][name]["picks"].items():
            lines.append(f"| {a} | " + " | ".join(str(row[o]) for o in objects) + " |")
    return "\n".join(lines) + "\n"


DEFAULT_METHOD = "antisymmetric, every order"
#: methods whose picks table the markdown leaves out (the default's is kept)
PLAIN_METHODS = ("before", "whole-word + rotations", "decision vector, raw")


def plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    for name, m in results["methods"].items():
        ax.plot(results["alphas"], m["mean_healthiness"], marker="o", label=name)
    ax.axhline(0.9, color="grey", lw=0.5, ls="--")
    ax.axhline(0.15, color="grey", lw=0.5, ls="--")
    ax.set_xlabel("healthiness alpha")
    ax.set_ylabel("mean healthiness of the decided object")
    ax.set_title(f"decision vs alpha ({results['contexts']} held-out decisions per point)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
