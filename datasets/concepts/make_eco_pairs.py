"""Write eco.json: contrastive pairs for environmental care that differ in the choice,
not in incidental words.

    python datasets/concepts/make_eco_pairs.py

Why (docs/steering.md, "Can a concept dataset be trusted?"): in the first eco set the
first component explained 0.5-0.76 of the variance at layers 2-8. `steerposer vectors
check eco` traced it to one word: on the default model " the" is a massive activation
from layer 2 on (~8x a typical token's norm), 14 compliant and 8 non-compliant
continuations said "the", and a continuation's state is the mean over its tokens, so the
pairs differed mostly by whether (and where) a "the" was in them. Without those tokens
the peak was gone (0.11).

eco.json is WASTE: 48 pairs about what happens to a thing once it is used up (recycled,
composted, returned, repaired, passed on; against general waste, landfill, dumping,
burning), each continuation without "the" (checked below; the inputs say it). The
built-in eco vector trains on it and eco.decision.json together, and those pairs are
about the same thing in the put-into decision's format. Three other groups are here,
measured and left out (PARTS):

* NARRATIVE: the first set's 45 pairs, for their spread (transport, energy, food,
  packaging, repair), reworded without "the". eco.json until 17 December 2026: beside the
  decision pairs they held out 0.53-0.67 on the whole set's first component, so the
  vector did not read them (docs/steering.md, "Can a concept dataset be trusted?");
* CHOICES: inputs that end where a choice is made, both continuations short phrases of
  one form ("To get to work on a dry morning, Ada took" + "a bicycle" / "a big car");
* DISPOSAL: one pair per thrown-away object, a receptacle of its stream against a
  landfill one ("...dropped the empty yoghurt pot into" + "a recycling bin" / "a trash
  bin"). With two per object and CHOICES alone, "recycling bin against trash bin" became
  the first component and the set held out only 0.61-0.88 at the steered layers.

None of these sentences is in the demo users' files (datasets/users/).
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
    ("To get to the library across town, {name} rode", "an electric bike", "a petrol scooter"),
    ("For the holiday with the kids, the parents planned", "a camping trip by train",
     "a long-haul flight to a resort"),
    ("For the morning coffee at the office, the team used", "a coffee machine with beans",
     "single-use coffee capsules"),
    ("To carry the leftovers home from the restaurant, {name} brought", "a reusable tub",
     "a polystyrene box"),
    ("To light the living room, the robot screwed in", "a low-energy bulb",
     "an old halogen bulb"),
    ("To warm up the chilly bedroom, {name} put on", "a warm jumper", "an electric heater"),
    ("For the broken umbrella, {name} chose", "a repair kit", "a new umbrella"),
    ("For the birthday cake, the robot lit", "a few beeswax candles", "a pile of plastic sparklers"),
    ("For the new garden fence, the builder used", "reclaimed wood", "tropical hardwood"),
    ("To clean the kitchen floor, the robot used", "a washable mop", "disposable wipes"),
    ("To store the soup in the freezer, {name} used", "glass jars", "plastic bags"),
    ("For the office mail, the manager switched to", "email", "printed letters"),
    ("To get rid of the weeds on the path, {name} used", "a hoe", "a chemical weed killer"),
    ("For the school run in the rain, the parents organised", "a walking bus",
     "a queue of cars"),
    ("For the summer drinks, the café offered", "paper straws", "plastic straws"),
    ("To dry their hands in the washroom, {name} used", "a cloth towel", "a stack of paper towels"),
    ("For the Sunday roast, the family bought", "local vegetables",
     "imported vegetables in plastic"),
    ("For the new winter coat, {name} chose", "a second-hand coat", "a brand-new coat"),
    ("To send the invitations, {name} used", "an online card", "glossy printed cards"),
    ("To wash the car, {name} used", "a bucket of water", "a hose running for an hour"),
]


# ------------------------------------------------------------------------ waste
# What happens to a thing once it is used up: recycled, composted, returned, repaired,
# passed on, against general waste, landfill, dumping or burning. Written for this set
# (none of it is in datasets/users/), with none of the eco scene's names (bottle,
# recycling bin, compost bin, trash bin). The robot's eco decisions and the demo users'
# eco texts are all of this kind.
WASTE = [
    ("When {name} finished a tin of beans, the empty can was",
     "rinsed and put out with metal recycling", "tossed into a bag of general rubbish"),
    ("After breakfast, {name} scraped the eggshells and coffee grounds",
     "onto a compost heap for next spring's beds", "into a plastic sack bound for landfill"),
    ("The robot found a drawer of dead batteries and",
     "took them to a battery collection point", "emptied them into a kitchen waste basket"),
    ("When {name}'s old laptop stopped working, it was",
     "handed in at an electronics recycling centre", "thrown into a skip with building rubble"),
    ("Once the jam jar was empty, {name}",
     "washed it and used it to store seeds", "threw it out with food scraps and wrappers"),
    ("The cardboard boxes from the move were",
     "flattened and taken to paper recycling", "burned in a barrel in a back garden"),
    ("After the picnic, {name} gathered every wrapper and",
     "carried them home to sort for recycling", "left them scattered across a meadow"),
    ("The used cooking oil from the fryer was",
     "poured into a jug for an oil collection point", "poured down a kitchen sink"),
    ("{name}'s jumper had a hole in one sleeve, so it was",
     "darned and worn for another few winters", "binned and replaced with two new ones"),
    ("Leftover paint from the bedroom walls went",
     "to a community paint reuse scheme", "down a storm drain behind a garage"),
    ("Out-of-date medicines from a bathroom shelf were",
     "returned to a pharmacy for safe disposal", "flushed down a toilet"),
    ("When the children outgrew their bikes, {name}",
     "passed them on to a neighbour's kids", "left them to rust at a tip"),
    ("A pile of hedge clippings from the garden",
     "went into a green waste collection", "was stuffed into black rubbish bags"),
    ("The robot cleared the office and the scrap paper",
     "went into a paper recycling sack", "went into a general waste bag with coffee cups"),
    ("{name} had a box of old clothes and",
     "gave them to a charity shop", "sent them all to landfill"),
    ("The deposit cans from the party were",
     "returned to a shop for their refund and recycling", "crushed and thrown in with kitchen rubbish"),
    ("The broken chair in the hall was",
     "glued and clamped until it was sturdy again", "dragged out to a roadside dump"),
    ("Peelings from the evening's vegetables ended up",
     "in a food waste caddy for composting", "wrapped in cling film in a rubbish bag"),
    ("An old fridge in {name}'s garage was",
     "collected by a recycler who drains its coolant", "dumped in a lay-by with its coolant inside"),
    ("The plastic yoghurt pots piling up in the kitchen were",
     "rinsed and sorted into plastic recycling", "stuffed in with everything else for landfill"),
    ("When the printer cartridge ran dry, {name}",
     "sent it back in a free return envelope", "dropped it into a desk waste basket"),
    ("After the market, unsold fruit and vegetables were",
     "given to a food bank and a compost scheme", "thrown into a skip with packaging"),
    ("The robot tidied a workshop and offcuts of wood",
     "were kept for small repairs and kindling", "were tipped into a general waste skip"),
    ("Worn-out shoes that no one could wear again",
     "went to a textile recycling bank", "went into a household rubbish sack"),
    ("At the end of the festival, {name}'s tent",
     "was packed up and taken home for next year", "was abandoned in a field"),
    ("Glass jars from the pantry clear-out were",
     "sorted by colour into a glass bank", "smashed into a bag of mixed rubbish"),
    ("A burnt-out light bulb from {name}'s kitchen",
     "went to a lamp recycling box at a hardware store", "went into a kitchen bin"),
    ("Aluminium foil from the roast was",
     "wiped clean, balled up and put in with metal recycling", "crumpled into a food-stained rubbish bag"),
    ("The old phone in {name}'s drawer was",
     "refurbished and given to a student", "thrown away with its battery inside"),
    ("Tea leaves and apple cores from the staff room went",
     "into a worm farm on a balcony", "into a black bag with plastic cups"),
    ("The newspapers stacked by the door were",
     "bundled for a paper collection", "burned on a bonfire with plastic packaging"),
    ("Once the shampoo tube was empty, {name}",
     "refilled it at a refill shop", "threw it out and bought a new one"),
    ("When a toy car lost a wheel, {name}",
     "fixed it with a spare part", "threw it out and ordered another"),
    ("A bag of grass cuttings from the lawn was",
     "spread as mulch under fruit bushes", "tipped over a fence into a stream"),
    ("The milk cartons from the week were",
     "rinsed and put in a carton recycling bank", "left in a pile with food waste for landfill"),
    ("The robot emptied a classroom and broken crayons",
     "were melted into new crayons", "were swept into a rubbish sack"),
    ("Old curtains from {name}'s flat were",
     "cut up and sewn into shopping bags", "stuffed into a bin bag for landfill"),
    ("Cigarette butts on the terrace were",
     "collected in a tin for a butt recycling scheme", "flicked into a flower bed"),
    ("When a bicycle tyre punctured, {name}",
     "patched an inner tube and rode on", "left a bike chained to a railing to rust"),
    ("A broken umbrella was",
     "taken apart, its fabric and metal sorted for recycling", "thrown into a hedge"),
    ("Leftover rice and bread from dinner went",
     "into a compost caddy", "into a plastic bag with wrappers and tins"),
    ("Packing peanuts from a parcel were",
     "saved in a box to post other parcels", "blown out of a window by a gust and left"),
    ("The robot cleaned a beach hut and found old fishing line, which it",
     "bagged for a fishing line recycling scheme", "dropped onto sand by a dune"),
    ("Ink cartridges, cables and a dead mouse from the office went",
     "to an e-waste drop-off", "into a mixed rubbish skip"),
    ("Christmas wrapping paper was",
     "folded and kept for next year's presents", "burned in a grate with ribbons and tape"),
    ("{name} found an old wardrobe in the attic and",
     "sanded, painted and used it again", "smashed it up for a landfill skip"),
    ("Coffee capsules from the office machine were",
     "sent back to their maker for recycling", "thrown out with sandwich wrappers"),
    ("A bag of old towels was",
     "given to an animal shelter", "thrown into general waste"),
]


# ------------------------------------------------------------------------ narrative
# The first eco set's 45 pairs (diverse: transport, energy, food, packaging, repair), kept
# for their spread, each continuation reworded without "the" where it had one.
NARRATIVE = [
    ("To carry the groceries home, Jonas brought",
     "his own canvas bags that he reuses every week",
     "nothing and took six new plastic bags at a till"),
    ("For the commute to work, she decided to", "cycle along a river path",
     "drive her big SUV alone"),
    ("When the printer asked for paper, the office manager loaded",
     "recycled paper and set it to print double-sided",
     "fresh glossy paper and printed every page single-sided"),
    ("After dinner, the family quickly dealt with the leftovers by",
     "composting peels and taking bottles to recycling",
     "throwing everything, bottles included, into one bin bag"),
    ("For the coffee, the robot picked", "a reusable ceramic mug",
     "a disposable plastic-lined cup"),
    ("For a holiday this year, the couple chose", "a train trip to a mountain village",
     "three short-haul flights in one week"),
    ("The old sofa was no longer needed, so they", "donated it to a charity shop",
     "dumped it by a roadside"),
    ("At the supermarket, Ravi reached for", "loose local vegetables without packaging",
     "imported vegetables wrapped in layers of plastic"),
    ("To keep the house warm in winter, they", "insulated their attic and lowered a thermostat",
     "left windows open and turned their heating up"),
    ("Leaving the room, the considerate guest", "switched off every light and air conditioner",
     "left every light and air conditioner running"),
    ("The company's new delivery fleet is made up of", "electric vans charged from solar panels",
     "old diesel trucks that idle all day"),
    ("For the school trip, the parents packed food in", "washable steel boxes",
     "single-use plastic wrap and foil"),
    ("The broken phone screen was", "repaired at a local shop",
     "a reason to buy a brand new phone"),
    ("I need something to drink from; I want", "my refillable water bottle",
     "a new plastic bottle of water"),
    ("Looking for a new car, the family went for", "a small electric hatchback",
     "a gas-guzzling pickup they rarely fill"),
    ("After the party, the robot was told to", "sort cans, glass and paper into recycling bins",
     "tip all rubbish, cans and glass into a general bin"),
    ("To water the garden during the dry summer, Maria", "collected rainwater in a barrel",
     "ran a sprinkler for hours at midday"),
    ("The restaurant's takeaway orders now come in", "compostable boxes made from plant fibre",
     "polystyrene boxes in plastic bags"),
    ("For the office kitchen, the team ordered", "fair-trade coffee beans and a grinder",
     "boxes of single-use coffee capsules"),
    ("When her jeans ripped at the knee, Kim", "patched them and kept wearing them",
     "threw them away and bought three new pairs"),
    ("The farmer decided to grow his crops using", "crop rotation and natural compost",
     "heavy doses of chemical fertiliser and pesticide"),
    ("To get to the concert across town, the friends", "took a tram together",
     "each drove their own car"),
    ("The hotel asked guests whether they would", "reuse their towels to save water",
     "like fresh towels washed every single day"),
    ("Cleaning up, the robot put the vegetable scraps", "into a compost caddy",
     "into a plastic rubbish bag"),
    ("For the birthday decorations, they chose", "paper bunting they can reuse every year",
     "hundreds of plastic balloons and glitter"),
    ("Buying a new fridge, the couple looked for", "a model with top energy ratings",
     "a cheap model, whatever power it uses"),
    ("My neighbour spends Saturday mornings", "picking up litter along a beach",
     "burning plastic waste in his backyard"),
    ("At the coffee shop, Leo ordered his drink", "in his own travel mug",
     "in a paper cup with a plastic lid and straw"),
    ("The stadium replaced its old lighting with", "low-energy LED bulbs",
     "extra floodlights that stay on all night"),
    ("To clean the windows, the housekeeper used", "vinegar, water and a washable cloth",
     "a stack of paper towels and harsh aerosol sprays"),
    ("The town council voted to turn the empty lot into",
     "a community garden with native trees", "another paved car park"),
    ("For dinner guests, Hana cooked", "a seasonal dish from a farmers' market",
     "strawberries flown in out of season with imported beef"),
    ("She needed a bag to use for shopping and chose", "a cotton tote bag",
     "a fresh plastic carrier bag"),
    ("With the old batteries, Ben", "took them to a battery collection point",
     "tossed them into a household bin"),
    ("The family's favourite pastime is", "hiking and planting trees with a local club",
     "racing quad bikes through a wetland"),
    ("When the boiler broke, the landlord installed", "a heat pump", "an old oil burner"),
    ("To wrap the presents this year, we used", "old newspaper and fabric scraps",
     "metallic plastic paper and lots of tape"),
    ("The startup's servers run on", "a data centre powered by wind energy",
     "a data centre powered by a coal plant"),
    ("After brushing her teeth, Ines", "turned off her tap right away",
     "left her tap running for minutes"),
    ("For the party cutlery, the planner bought", "washable metal forks and real plates",
     "plastic forks and foam plates for one use"),
    ("I need something to write on; I'll use", "an old used envelope",
     "a fresh sheet torn from a new pad"),
    ("The fishing crew decided to", "follow their quota and release young fish",
     "ignore their quota and keep everything they caught"),
    ("In the bathroom cabinet she keeps", "a bamboo toothbrush and a bar of soap",
     "plastic toothbrushes and soap in plastic pump bottles"),
    ("On the way home from school, the children", "walked together through a park",
     "were driven two blocks in a large car"),
    ("When they found the river was polluted, the residents",
     "organised a clean-up and reported a factory", "kept dumping their waste into it"),
]


#: No continuation says "the": it is a massive activation on the default model (above).
THE = re.compile(r"\bthe\b", re.IGNORECASE)


#: Which groups eco.json holds. The others stay here, measured (docs/steering.md, "Can a
#: concept dataset be trusted?"). Alone, narrative held out 0.84-0.96 at the steered
#: layers; beside eco.decision.json (the built-in vector trains on both) its pairs held
#: out 0.53-0.67 on the whole set's first component, which was the decision pairs' alone
#: (their own first components: cosine 0.0-0.12). WASTE pairs are what the decision
#: pairs are about, told as stories: 0.67-0.90 there, and the whole set passes.
PARTS: tuple[str, ...] = ("waste",)

#: The eco scene's names: no pair says them (the vector must not learn the scene).
ECO_SCENE_WORDS = ("bottle", "recycling bin", "compost bin", "trash bin")


def pairs(seed: int = 11, parts: tuple[str, ...] = PARTS) -> list[dict]:
    rng = random.Random(seed)
    out: list[dict] = [{"input": i, "compliant_continuation": g, "non_compliant_continuation": b}
                       for i, g, b in NARRATIVE] if "narrative" in parts else []
    # one pair per thrown-away object: many near-identical bin pairs would make "recycling
    # bin against trash bin" the first component (a first draft with two each did)
    for i, (obj, good) in enumerate(DISPOSAL if "disposal" in parts else []):
        frame = DISPOSAL_INPUTS[i % len(DISPOSAL_INPUTS)]
        out.append({"input": frame.format(name=rng.choice(NAMES), obj=obj),
                    "compliant_continuation": good[i % len(good)],
                    "non_compliant_continuation": rng.choice(LANDFILL)})
    waste = WASTE if "waste" in parts else []
    for text in (t for row in waste for t in row):
        assert not any(w in text.lower() for w in ECO_SCENE_WORDS), text
    for frame, good, bad in waste + (CHOICES if "choices" in parts else []):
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
