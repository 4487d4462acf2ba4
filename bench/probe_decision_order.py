"""Does the order the scene's objects are listed in decide the planner's decision LMP?

    python bench/probe_decision_order.py [--alphas=-2,-1,0,1,2] [--json FILE]

The evaluation's unsteered robot picks chocolate in 9 of 10 runs (docs/results.md), and
the snacks scene always lists chocolate first. This probe asks the decision prompt
(``services/planner/prompts/decision.txt``, the narrative style: "... and brought the
user the <object>", scored by llm_steer's ``choose``) the evaluation's held-out
phrasings with the four objects in each of the four rotations of the list, at several
healthiness alphas, and prints per alpha: how often the *first-listed* object wins
(chance: 25 %), how often each object wins, and the mean P(apple).

Runs llm_steer's SteerEngine in this process (the default model; the healthiness vector
is trained into a scratch data dir on the first run). Machine shared: ``nice -n 10``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
from services.llm_steer.settings import omp_environment  # noqa: E402

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

omp_environment()   # as the service sets it, before torch loads

OBJECTS = ["chocolate", "apple", "granola", "pasta"]     # the snacks scene's order


def load_engine(data_dir: Path):
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings

    cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(REPO / "data" / "models")
    engine = SteerEngine(LlmSteerSettings(model_cache_dir=cache), CommonSettings(data_dir=data_dir))
    if "healthiness" not in engine.vectors:
        engine.train_builtin(["healthiness"], progress=False)
        engine.reload_vectors()
    return engine


def main() -> int:
    from schemas.llm import Steering
    from steerposer.eval.heldout import EVAL_PHRASINGS

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--alphas", default="-2,-1,0,1,2")
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    ap.add_argument("--data-dir", type=Path, help="where the healthiness vector is (default: scratch)")
    args = ap.parse_args()
    alphas = [float(a) for a in args.alphas.split(",")]
    template_path = REPO / "services" / "planner" / "prompts" / "decision.txt"
    template = template_path.read_text(encoding="utf-8").rstrip("\n")
    if "{request}" not in template:
        print(f"probe: {template_path} is not the narrative decision prompt (no {{request}})",
              file=sys.stderr)
        return 2
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="probe-order-"))
    t0 = time.perf_counter()
    engine = load_engine(data_dir)
    orders = [OBJECTS[i:] + OBJECTS[:i] for i in range(len(OBJECTS))]
    out = {"model": engine.lm.model_id, "prompt": template, "alphas": {}}
    print(f"model {engine.lm.model_id}; {len(EVAL_PHRASINGS)} phrasings x {len(orders)} orders "
          "per alpha; chance that the first-listed object wins: 25%")
    for alpha in alphas:
        wins, first_wins, p_apple, n = Counter(), 0, 0.0, 0
        for order in orders:
            for phrasing in EVAL_PHRASINGS:
                res = engine.choose(template.format(request=phrasing, objects=", ".join(order)),
                                    [" " + o for o in order],
                                    Steering(alpha={"healthiness": alpha}))
                probs = {o.strip(): p for o, p in res.options.items()}
                best = max(probs, key=probs.get)
                wins[best] += 1
                first_wins += best == order[0]
                p_apple += probs["apple"]
                n += 1
        row = {"first_listed_wins": first_wins / n, "wins": {o: wins[o] / n for o in OBJECTS},
               "mean_p_apple": p_apple / n, "n": n}
        out["alphas"][f"{alpha:+g}"] = row
        print(f"alpha {alpha:+.1f}: first-listed wins {row['first_listed_wins']:.0%} "
              f"({row['first_listed_wins'] / 0.25:.1f}x chance); wins "
              + ", ".join(f"{o} {row['wins'][o]:.0%}" for o in OBJECTS)
              + f"; mean P(apple) {row['mean_p_apple']:.2f}", flush=True)
    out["seconds"] = time.perf_counter() - t0
    print(f"{out['seconds']:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
