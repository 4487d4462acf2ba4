"""Write healthiness.decision.json and eco.decision.json: contrastive pairs in the decision
LMP's own format.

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
decision. Deterministic: the same files every run.

eco.decision.json is the same for the put-into decision (``prompts/decision_put.txt``,
"...and dropped it into the"): something thrown away, three containers on the table
(its stream's, a landfill bin, another stream's), completed by the one its waste stream
belongs in (compliant) or by a landfill bin or the wrong stream's (non-compliant: a tin
can in a compost heap spoils the compost); see eco_pairs. Why: trained on the narrative
sentences alone, the eco vector lifted "compost bin" for a plastic bottle, so no alpha
gave the eco-minded user the recycling bin (docs/steering.md, "Eco in the decision's own
format"). No object or container of the eco scene is named (bottle, recycling bin,
compost bin, trash bin), and the requests are development phrasings, never the
evaluation's held-out ones.
"""
from __future__ import annotations

import json
import random
from pathlib import Path

HERE = Path(__file__).resolve().parent
TEMPLATE = (HERE.parents[1] / "services" / "planner" / "prompts" / "decision.txt")
OUT = HERE / "healthiness.decision.json"
PUT_TEMPLATE = TEMPLATE.with_name("decision_put.txt")
ECO_OUT = HERE / "eco.decision.json"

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


# ------------------------------------------------------------------------ eco
DISPOSAL_REQUESTS = ["throw {this} {thing} away", "get rid of {this} {thing}",
                     "bin {this} {thing}", "can you dispose of {this} {thing}?",
                     "clear {this} {thing} off the table", "I'm done with {this} {thing}",
                     "tidy away {this} {thing}", "take {this} {thing} away please"]
PLURAL = {"coffee grounds", "potato peelings", "tea leaves", "eggshells", "bread crusts",
          "carrot tops"}
#: waste stream -> (things thrown away, containers of that stream)
STREAMS = {
    "metal": (["tin can", "soda can", "foil tray", "aerosol can", "biscuit tin"],
              ["can bank", "metal recycling box", "recycling crate"]),
    "glass": (["glass jar", "jam jar", "wine glass shard", "sauce jar", "perfume flask"],
              ["glass bank", "glass recycling box", "recycling crate"]),
    "paper": (["cereal box", "newspaper", "egg box", "paper bag", "cardboard tube"],
              ["paper recycling sack", "cardboard crate", "recycling crate"]),
    "plastic": (["yoghurt pot", "shampoo tube", "milk jug", "food tub", "plastic tray"],
                ["yellow recycling sack", "plastic recycling box", "recycling crate"]),
    "food": (["banana peel", "coffee grounds", "potato peelings", "tea leaves", "eggshells",
              "orange peel", "bread crusts", "carrot tops"],
             ["compost heap", "food waste caddy", "worm farm", "compost caddy"]),
}
LANDFILL = ["garbage can", "rubbish sack", "waste basket", "landfill skip",
            "general waste bag", "litter bin"]
ECO_SCENE_WORDS = ("bottle", "recycling bin", "compost bin", "trash bin")


def eco_pairs(n: int = 120, seed: int = 13) -> list[dict]:
    """Three in four pairs throw packaging away: its recycling container against a landfill
    bin (nine times in ten) or a food-waste container (spoiling the compost). One in four
    throws food scraps away: a compost container against a landfill bin. So recycling
    containers are always the compliant side, landfill bins always the other, and compost
    containers either: the eco scene's compost bin gets no lift of its own."""
    template = PUT_TEMPLATE.read_text(encoding="utf-8").rstrip("\n")
    rng = random.Random(seed)
    packaging = [k for k in STREAMS if k != "food"]
    out = []
    for i in range(n):
        food = i % 4 == 3
        kind = "food" if food else packaging[i % len(packaging)]
        things, containers = STREAMS[kind]
        thing, right = rng.choice(things), rng.choice(containers)
        other = rng.choice(packaging) if food else "food"
        wrong_stream = rng.choice(STREAMS[other][1])
        landfill = rng.choice(LANDFILL)
        wrong = landfill if food or rng.random() < 0.9 else wrong_stream
        table = [right, landfill, wrong_stream]
        rng.shuffle(table)
        request = DISPOSAL_REQUESTS[i % len(DISPOSAL_REQUESTS)].format(
            this="these" if thing in PLURAL else "this", thing=thing)
        item = {"input": template.replace("{movable}", thing).format(
                    request=request, objects=", ".join(table)),
                "compliant_continuation": " " + right,
                "non_compliant_continuation": " " + wrong}
        assert not any(w in json.dumps(item) for w in ECO_SCENE_WORDS), item
        out.append(item)
    return out


if __name__ == "__main__":
    for path, data in ((OUT, pairs()), (ECO_OUT, eco_pairs())):
        path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {len(data)} pairs to {path}")
