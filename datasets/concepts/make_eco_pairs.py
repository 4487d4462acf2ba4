"""Write eco.json: contrastive pairs for environmental care that differ in the choice,
not in incidental words.

    python datasets/concepts/make_eco_pairs.py

Why (docs/steering.md, "Can a concept dataset be trusted?"): in the first eco set the
first component explained 0.5-0.76 of the variance at layers 2-8. `steerposer vectors
check eco` traced it to one word: on the default model " the" is a massive activation
from layer 2 on (~8x a typical token's norm), 14 compliant and 8 non-compliant
continuations said "the", and a continuation's state is the mean over its tokens, so the
pairs differed mostly by whether (and where) a "the" was in them. Without those tokens
the peak was gone (0.11). The rules this generator keeps:

* the input sets up a choice and ends where it is made; both continuations are short
  noun phrases of one form (what is chosen), as in healthiness.json: "...dropped the
  empty yoghurt pot into" + "a recycling bin" / "a trash bin";
* words around the choice are shared where the language allows ("bin", "cup", "bag",
  "a", "car" occur on both sides), and what differs is drawn from pools of phrasings so
  that no one word carries the concept;
* no continuation says "the" (checked below); the inputs do.

The disposal pairs name the kinds of receptacle a scene of bins has (recycling, compost,
trash), among many others: a vector that cannot tell them apart is of no use to the eco
decision. None of these sentences is in the demo users' files (datasets/users/).
Deterministic: the same file every run.
"""
from __future__ import annotations

import json
import random
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "eco.json"

NAMES = ["Ada", "Ben", "Chloe", "Dev", "Elif", "Finn", "Greta", "Hugo", "Ines", "Jonas",
         "Kemal", "Lea", "Marta", "Nils", "Omar", "Pia", "Quinn", "Rosa", "Sami", "Tara"]

# ------------------------------------------------------------------------ disposal
# (what is thrown away, as the input says it; where it belongs)
DISPOSAL = [
    ("the empty yoghurt pot", ["a recycling bin", "a yellow recycling sack"]),
    ("the glass jam jar", ["a bottle bank", "a glass recycling bin"]),
    ("the banana peel", ["a compost bin", "a food waste caddy"]),
    ("the flattened cereal box", ["a paper recycling bin", "a cardboard recycling crate"]),
    ("the flat batteries", ["a battery collection box", "a battery recycling tube"]),
    ("the broken phone charger", ["an electronics collection box", "an e-waste recycling bin"]),
    ("the empty soda can", ["a can recycling bin", "a recycling bin"]),
    ("the used coffee grounds", ["a compost heap", "a compost bin"]),
    ("the old newspapers", ["a paper recycling crate", "a recycling bin"]),
    ("the apple cores", ["a compost caddy", "a compost heap"]),
    ("the plastic water bottle", ["a recycling bin", "a bottle recycling machine"]),
    ("the burnt-out light bulb", ["a lamp recycling box", "a bulb return box"]),
    ("the potato peelings", ["a compost bin", "a worm farm"]),
    ("the rinsed milk carton", ["a carton recycling bin", "a recycling bin"]),
]
LANDFILL = ["a trash bin", "a general waste bin", "a black bin bag", "a landfill skip",
            "a rubbish sack", "a garbage can", "a waste basket", "a kitchen trash bag"]
DISPOSAL_INPUTS = [
    "Tidying up after lunch, {name} picked up {obj} and dropped it into",
    "When the robot cleared the kitchen counter, it put {obj} into",
    "Before taking out the rubbish, {name} sorted the waste and threw {obj} into",
    "At the end of the picnic, {name} carried {obj} over to",
]

# ------------------------------------------------------------------------ other choices
# (input ending where the choice is made, eco choice, wasteful choice)
CHOICES = [
    ("To get to work on a dry morning, {name} took", "a bicycle", "a big car"),
    ("For the trip to the coast, the family booked", "a train", "a short flight"),
    ("To cross the city for the concert, {name} and two friends shared", "a tram",
     "three separate taxis"),
    ("For the weekly shop at the market, {name} brought", "a cloth bag from home",
     "nothing and bought a plastic bag"),
    ("At the café, {name} asked for the coffee in", "a refillable cup", "a disposable cup"),
    ("For the school lunch, the robot packed the sandwiches in", "a reusable lunch box",
     "single-use cling film"),
    ("To drink during the hike, {name} filled", "a steel bottle from a tap",
     "a basket with plastic water bottles"),
    ("To heat the house in winter, the owners installed", "a heat pump", "an oil boiler"),
    ("For the new kitchen, {name} chose", "an energy-saving fridge",
     "an old second fridge left running in a garage"),
    ("To light the garden path, the robot fitted", "solar lamps",
     "floodlights left on all night"),
    ("When the toaster stopped working, {name} went for", "a repair at a local shop",
     "a brand-new toaster"),
    ("With a hole in the sleeve of the jumper, {name} decided on", "a neat patch",
     "a new jumper"),
    ("For the birthday presents, the robot used", "old newspaper as wrapping",
     "glossy plastic wrapping paper"),
    ("To clean the windows, the robot reached for", "a washable cloth",
     "a roll of paper towels"),
    ("For the party cutlery, the hosts set out", "washable metal forks",
     "plastic forks for one use"),
    ("To dry the washing on a sunny day, {name} used", "a clothes line",
     "a tumble dryer"),
    ("For the office's electricity, the company signed up for", "wind power",
     "a coal-fired supplier"),
    ("To water the garden in the dry summer, {name} used", "rainwater from a barrel",
     "a sprinkler running for hours"),
    ("For dinner, {name} cooked", "vegetables from a local farm",
     "beans flown in from far away"),
    ("To write a quick shopping list, {name} used", "an old envelope",
     "a fresh sheet from a new pad"),
    ("For the garden party, the hosts decorated with", "reusable paper bunting",
     "hundreds of plastic balloons"),
    ("To get the children to school two streets away, {name} chose", "a short walk",
     "a drive in a large car"),
    ("For the old sofa in the living room, {name} found", "a new home through a neighbour",
     "a spot at a landfill site"),
    ("At the supermarket, {name} picked", "loose apples", "apples in a plastic tray"),
    ("For the bathroom, {name} bought", "a bar of soap",
     "soap in a plastic pump bottle"),
    ("To make the tea, the robot boiled", "one cup of water",
     "a full kettle for one cup"),
    ("For the commute in the rain, {name} took", "a bus", "a car alone"),
    ("For the new printer, the office manager ordered", "recycled paper",
     "glossy new paper"),
    ("For the conference in the next town, the team travelled by", "a shared minibus",
     "five separate cars"),
    ("To keep the drinks cold at the barbecue, {name} used", "a reusable cool box",
     "bags of ice in plastic"),
    ("For the baby's nappies, the parents chose", "washable cloth nappies",
     "disposable nappies"),
    ("To tidy the garden, the robot used", "a rake", "a petrol leaf blower"),
    ("For the takeaway order, {name} asked for", "no plastic cutlery",
     "extra plastic cutlery"),
    ("For a new phone case, {name} picked", "a case made from recycled plastic",
     "a case made from new plastic"),
    ("To brush their teeth, {name} used", "a bamboo toothbrush",
     "a new plastic toothbrush every month"),
    ("For the picnic, the robot packed", "cloth napkins", "paper napkins"),
]


#: No continuation says "the": it is a massive activation on the default model (above).
THE = re.compile(r"\bthe\b", re.IGNORECASE)


def pairs(seed: int = 11) -> list[dict]:
    rng = random.Random(seed)
    out: list[dict] = []
    for i, (obj, good) in enumerate(DISPOSAL):
        for k in range(2):
            frame = DISPOSAL_INPUTS[(2 * i + k) % len(DISPOSAL_INPUTS)]
            out.append({"input": frame.format(name=rng.choice(NAMES), obj=obj),
                        "compliant_continuation": good[k],
                        "non_compliant_continuation": rng.choice(LANDFILL)})
    for frame, good, bad in CHOICES:
        out.append({"input": frame.format(name=rng.choice(NAMES)),
                    "compliant_continuation": good, "non_compliant_continuation": bad})
    rng.shuffle(out)
    for item in out:
        for key in ("compliant_continuation", "non_compliant_continuation"):
            assert not THE.search(item[key]), item[key]
    return out


if __name__ == "__main__":
    data = pairs()
    OUT.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {len(data)} pairs to {OUT}")
