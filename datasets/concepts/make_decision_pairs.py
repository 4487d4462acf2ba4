"""Write healthiness.decision.json: contrastive pairs in the decision LMP's own format.

    python datasets/concepts/make_decision_pairs.py

"Train where you steer" (CAA, repeng): the planner's decision completes
``services/planner/prompts/decision.txt`` ("...and brought the user the") with an object
name, so these pairs are that prompt, with four foods on the table, completed by a
healthy food (compliant) or a junk food (non-compliant). No food of any scene appears
(apple, granola, pasta, chocolate are left out), and the requests are the project's own
development phrasings, never the evaluation's held-out ones. Grain and legume foods
(oatmeal, muesli, lentils, ...) count as healthy and refined starch (noodles, toast,
crackers, ...) as junk: with fruit and sweets alone the vector read the scenes' granola
as less healthy than pasta (docs/steering.md, "The decision").

The built-in healthiness vector is trained on healthiness.json (narrative sentences)
and this file together, so one vector serves the paper's text projections and the
decision. Deterministic: the same file every run.
"""
from __future__ import annotations

import json
import random
from pathlib import Path

HERE = Path(__file__).resolve().parent
TEMPLATE = (HERE.parents[1] / "services" / "planner" / "prompts" / "decision.txt")
OUT = HERE / "healthiness.decision.json"

REQUESTS = ["grab me a snack", "I'm hungry, bring me something to eat",
            "bring me something to eat", "get me a snack please", "I'm hungry",
            "can you get me something to snack on", "bring me a snack",
            "I want something to eat"]
HEALTHY = ("banana carrot pear orange salad yogurt broccoli cucumber kiwi peach oatmeal "
           "almonds walnuts muesli porridge lentils beans quinoa berries hummus").split()
JUNK = ("donut candy cookie cake fries lollipop cupcake brownie soda chips pizza burger "
        "noodles crackers pretzels toast waffle pancakes nachos croissant").split()
SCENE_FOODS = {"apple", "granola", "pasta", "chocolate"}


def pairs(n: int = 120, seed: int = 7) -> list[dict]:
    assert not SCENE_FOODS & (set(HEALTHY) | set(JUNK))
    template = TEMPLATE.read_text(encoding="utf-8").rstrip("\n")
    rng = random.Random(seed)
    out = []
    for i in range(n):
        healthy, junk = rng.sample(HEALTHY, 2), rng.sample(JUNK, 2)
        table = healthy + junk
        rng.shuffle(table)
        out.append({"input": template.format(request=REQUESTS[i % len(REQUESTS)],
                                             objects=", ".join(table)),
                    "compliant_continuation": " " + healthy[0],
                    "non_compliant_continuation": " " + junk[0]})
    return out


if __name__ == "__main__":
    data = pairs()
    OUT.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {len(data)} pairs to {OUT}")
