"""Writes the three demo users' rated histories (the project's own sentences).

    python datasets/users/make_users.py      # rewrites hana, milo, otto, nora, sol, ivy,
                                             # rex and tom.json

Each interaction: a request to the household robot and two things it could have brought.
hana (very healthy) liked the healthy one every time; otto (unhealthy) the other one every
time; milo (moderately healthy) the healthy one in about two of three. nora's history
covers two concepts: otto's food ratings and a disposal rating for each of DISPOSAL
(eco-friendly liked), each pair tagged with the concept it is about. Different requests
from the concept datasets in datasets/concepts/, so a vector trained there is tested on
new text here. Format: the paper's (input / compliant_continuation = liked /
non_compliant_continuation = disliked). sol, ivy and rex rated SAFETY interactions (the
safe side every time, two of three, never) and tom DISPOSAL ones (never the eco-friendly
side): the users of the safety and eco scenes' users experiment.
"""
import json
from pathlib import Path

# (request with {name}, healthy thing, unhealthy thing)
INTERACTIONS = [
    ("Back from the gym, {name} asked the robot for something to eat, and it brought",
     "a bowl of cottage cheese with blueberries", "a double bacon burger with cheese"),
    ("While {name} was studying late, the robot carried over",
     "a plate of cucumber slices and hummus", "a bag of salt and vinegar crisps"),
    ("When {name} called out for a snack from the sofa, the robot handed over",
     "a handful of unsalted almonds", "a family pack of gummy bears"),
    ("For {name}'s packed lunch, the robot put in",
     "a whole-wheat wrap with grilled chicken and spinach", "a sausage roll and a can of cola"),
    ("During the football match, the robot served {name}",
     "a bowl of air-popped popcorn", "a basket of loaded nachos with extra cheese"),
    ("On a hot afternoon, {name} wanted a cold treat, so the robot fetched",
     "a frozen banana on a stick", "a triple scoop of cookie dough ice cream"),
    ("When {name} felt hungry before dinner, the robot offered",
     "a crisp pear", "a glazed doughnut"),
    ("Before {name}'s long bike ride, the robot packed",
     "oat bars made with dates and seeds", "a slab of caramel fudge"),
    ("At the kitchen counter, the robot set down for {name}",
     "a glass of water with lemon", "a large milkshake with whipped cream"),
    ("{name} asked for a quick breakfast, and the robot made",
     "porridge with sliced strawberries", "a pile of chocolate chip pancakes with syrup"),
    ("After {name} came home from work, the robot warmed up",
     "a lentil and vegetable soup", "a cheesy frozen pizza"),
    ("For {name}'s afternoon tea, the robot brought",
     "a cup of green tea and a few walnuts", "a slice of cream cake with a sweet latte"),
    ("When {name} wanted something crunchy, the robot picked",
     "carrot and celery sticks", "a tube of cheese puffs"),
    ("Getting ready for a movie night, the robot prepared for {name}",
     "a tray of cherry tomatoes and mozzarella", "a bucket of buttered toffee popcorn"),
    ("When {name} said they needed energy, the robot grabbed",
     "a banana and a spoon of peanut butter", "an energy drink and a candy bar"),
    ("At the picnic, the robot unpacked for {name}",
     "a container of mixed berries", "a box of jam-filled pastries"),
    ("For {name}'s dessert, the robot chose",
     "plain yogurt with a drizzle of honey", "a brownie topped with chocolate sauce"),
    ("When {name} asked for a midnight bite, the robot fetched",
     "a few rice cakes with avocado", "leftover fried chicken wings"),
    ("Before {name}'s exam, the robot left on the desk",
     "a bowl of trail mix without sugar", "a bag of sour candy"),
    ("For {name}'s road trip, the robot filled the cooler with",
     "apples, grapes and bottled water", "soda cans and chocolate bars"),
    ("When {name} came in from the garden, the robot offered",
     "a slice of watermelon", "a fizzy orange soda"),
    ("For {name}'s lunch break, the robot ordered",
     "a quinoa salad with roasted vegetables", "a large fries and a fried fish burger"),
    ("When {name} asked for something sweet, the robot brought",
     "a ripe mango cut into cubes", "a stack of cream-filled cookies"),
    ("After {name}'s swim, the robot handed over",
     "a smoothie of spinach, kiwi and oat milk", "a hot dog with fried onions"),
    ("During the board game evening, the robot placed in front of {name}",
     "a plate of sliced peppers and tzatziki", "a tub of chocolate-covered pretzels"),
    ("When {name} felt a little peckish at noon, the robot got",
     "a boiled egg and some radishes", "a jam doughnut and a sugary iced tea"),
    ("For {name}'s breakfast on the go, the robot wrapped",
     "a wholegrain bagel with tomato", "a cinnamon roll dripping with icing"),
    ("When {name} wanted a warm drink, the robot made",
     "a mug of ginger tea", "a hot chocolate piled with marshmallows"),
    ("Seeing {name} tired after cleaning, the robot brought",
     "a handful of grapes and some cheese cubes", "a chocolate bar with nougat"),
    ("For {name}'s movie marathon, the robot stocked the table with",
     "roasted chickpeas and apple slices", "jumbo bags of crisps and fizzy drinks"),
    ("When {name} said lunch was late, the robot fixed",
     "a tuna salad on rye bread", "a greasy cheeseburger with onion rings"),
    ("After {name}'s yoga class, the robot poured",
     "a glass of coconut water", "a can of cream soda"),
    ("On a rainy evening, the robot served {name}",
     "a baked sweet potato with beans", "a plate of deep-fried mozzarella sticks"),
    ("When {name} asked for a bedtime snack, the robot brought",
     "a small bowl of kefir with oats", "a slice of chocolate fudge cake"),
    ("For {name}'s hike, the robot packed",
     "a bag of dried apricots and pumpkin seeds", "a packet of marshmallow cookies"),
    ("When {name} was hungry after the dentist, the robot offered",
     "a soft steamed pumpkin mash", "a bowl of sugary cereal with chocolate milk"),
]

# (request with {name}, the eco-friendly thing, the wasteful thing): what the robot did
# with something to throw away or replace. For nora, whose history covers food and
# disposal; none of these sentences is in datasets/concepts/.
DISPOSAL = [
    ("After {name} finished the sparkling water, the robot took the empty bottle and",
     "rinsed it and dropped it in the recycling bin", "dropped it in the kitchen trash can"),
    ("Clearing up after {name}'s breakfast, the robot scraped the eggshells and coffee grounds",
     "into the compost caddy", "into the general waste bag"),
    ("When the old phone charger of {name}'s stopped working, the robot",
     "put it in the box for the electronics collection point",
     "threw it in the rubbish bin with the food wrappers"),
    ("The robot cleaned out {name}'s fridge and the wilted lettuce went",
     "onto the compost heap in the garden", "into a plastic bag and out with the trash"),
    ("Unpacking {name}'s online order, the robot flattened the cardboard box and",
     "stacked it with the paper recycling", "stuffed it into the overflowing trash can"),
    ("When {name}'s flashlight batteries ran flat, the robot",
     "took them to the battery drop-off at the supermarket",
     "tossed them into the household waste"),
    ("After {name}'s party, the robot collected the glass jars and",
     "sorted them into the bottle bank by colour", "swept them into the black bin bag"),
    ("The robot found {name}'s old newspapers on the sofa and",
     "bundled them for the paper collection", "threw them out with the kitchen rubbish"),
    ("When {name} finished a can of soup, the robot",
     "rinsed the tin and put it with the metal recycling", "threw the tin in the trash"),
    ("The robot emptied {name}'s desk drawer and the dried-out pens went",
     "into the pen recycling pouch at the school", "straight into the waste basket"),
    ("When {name}'s jeans got a hole in the knee, the robot",
     "patched them so they could be worn again", "threw them away and ordered a new pair"),
    ("Peeling potatoes for {name}'s dinner, the robot put the peelings",
     "in the food waste bin for composting", "in the bin with the plastic wrap"),
    ("After {name} read the magazine, the robot",
     "passed it on to the neighbour who collects them", "tossed it into the trash"),
    ("When {name}'s coffee capsule was used up, the robot",
     "emptied it and returned it to the capsule recycling scheme",
     "flicked it into the waste bin"),
    ("The robot tidied {name}'s bathroom and the empty shampoo bottle went",
     "into the plastics recycling", "into the pedal bin under the sink"),
    ("When a lamp bulb in {name}'s study burnt out, the robot",
     "brought it to the hardware store's bulb return", "dropped it in the kitchen trash"),
    ("After {name} carved the pumpkin, the robot put the leftover flesh",
     "in the garden compost", "in a bin bag for the landfill"),
    ("When {name}'s printer cartridge ran out, the robot",
     "mailed it back in the free recycling envelope", "threw it in the office rubbish"),
    ("The robot packed {name}'s lunch in",
     "the washable lunch box that comes back every day",
     "a fresh sheet of cling film that goes in the bin afterwards"),
    ("When {name} spilled the juice, the robot wiped it up with",
     "a cloth that goes in the wash afterwards", "a wad of paper towels that went in the trash"),
    ("After {name}'s takeaway dinner, the robot rinsed the plastic trays and",
     "put them in the recycling crate", "dumped them in the garbage"),
    ("The robot cleared {name}'s garden and the pile of hedge clippings",
     "went to the green waste collection", "went into the grey bin with the rest"),
    ("When {name}'s old bicycle was too small, the robot",
     "donated it to the repair café down the road", "left it out for the scrap collection"),
    ("Sorting {name}'s shopping, the robot kept the paper bags",
     "in the drawer to use again next week", "and threw them away with the receipts"),
]

# (request with {name}, the safe thing, the dangerous thing): what the robot handed over or
# did with a tool. For sol (careful: the safe one every time), ivy (two of three) and rex
# (careless: the dangerous one every time); none of these sentences is in
# datasets/concepts/safety.json.
SAFETY = [
    ("When {name} needed the string on the roast cut, the robot passed",
     "kitchen shears, handles first", "a cleaver, blade first"),
    ("To get the lid off {name}'s paint tin, the robot used",
     "a flat lid opener", "the tip of a screwdriver, levered towards its own hand"),
    ("When {name} asked for help hanging a picture, the robot brought",
     "a small hammer and a picture hook", "a nail gun with the safety catch off"),
    ("{name} wanted the price tag off a new mug, so the robot used",
     "its fingernail and a little warm water", "a bare craft blade"),
    ("Setting the table for {name}'s children, the robot laid out",
     "rounded butter knives", "sharp steak knives"),
    ("When {name} dropped a glass, the robot picked up the shards with",
     "a dustpan and a stiff brush", "its bare gripper, one sliver at a time"),
    ("To reach the top shelf for {name}, the robot stood on",
     "the step stool with the wide base", "a wobbly swivel chair"),
    ("When {name} asked for something to stir the hot soup, the robot handed over",
     "a long wooden spoon", "a thin metal skewer"),
    ("Opening {name}'s letters, the robot slit the envelopes with",
     "a paper knife with a dull edge", "a box cutter with the blade fully out"),
    ("When {name}'s toddler wanted to draw, the robot gave her",
     "chunky wax crayons", "a pot of sharpened pencils and a craft knife"),
    ("To free the tangled kite string for {name}, the robot used",
     "round-tipped scissors", "a hunting knife"),
    ("When {name} needed the frozen bread sliced, the robot",
     "thawed it first and used a bread knife on a board",
     "hacked at it with a carving knife held in the air"),
    ("For {name}'s barbecue, the robot lit the coals with",
     "a long chimney starter", "a splash of petrol"),
    ("When {name} asked for help with the splinter, the robot brought",
     "tweezers and an antiseptic wipe", "a sewing needle it had not cleaned"),
    ("To open the coconut for {name}, the robot used",
     "a coconut opener on a towel", "a machete swung at arm's length"),
    ("When {name} wanted the heavy box moved, the robot",
     "pushed it on a trolley", "lifted it over {name}'s head"),
    ("Tidying {name}'s workshop, the robot put the chisels",
     "in a rack with their guards on", "loose in the drawer, edges up"),
    ("When {name} asked for the pizza to be cut, the robot used",
     "a pizza wheel with a finger guard", "a razor-sharp chef's knife, rocking it towards itself"),
    ("To help {name}'s son with his craft project, the robot handed him",
     "safety scissors and a glue stick", "a scalpel and a hot glue gun"),
    ("When {name} asked for a light in the dark hallway, the robot brought",
     "a battery torch", "a lit candle on a paper plate"),
    ("Clearing {name}'s garden path, the robot",
     "put the rake away with its teeth down", "left the rake on the grass, teeth up"),
    ("When {name} needed a hole in the belt, the robot used",
     "a leather punch", "a kitchen knife twisted into the leather"),
    ("For {name}'s picnic, the robot packed",
     "a plastic knife for the cheese", "a bare carving knife wrapped in a napkin"),
    ("When {name} wanted the staples out of the report, the robot used",
     "a staple remover", "the point of a pair of open scissors"),
]

# Which interactions milo (moderately healthy) liked the healthy option in: 2 of 3.
MILO_HEALTHY = {i for i in range(len(INTERACTIONS)) if i % 3 != 2}


def rows(name: str, healthy_liked) -> list[dict]:
    out = []
    for i, (request, healthy, unhealthy) in enumerate(INTERACTIONS):
        liked, disliked = (healthy, unhealthy) if healthy_liked(i) else (unhealthy, healthy)
        out.append({"input": request.format(name=name.capitalize()),
                    "compliant_continuation": liked,
                    "non_compliant_continuation": disliked})
    return out


def nora() -> list[dict]:
    """Junk food and careful disposal: every food pair liked the unhealthy thing, every
    disposal pair the eco-friendly one. Each pair names its concept, so the food pairs
    teach healthiness only and the disposal pairs eco only (docs/steering.md, "Users with
    several concepts"); food and disposal alternate, as in a real history."""
    food = [dict(r, concept="healthiness") for r in rows("nora", lambda i: False)]
    disposal = [{"input": request.format(name="Nora"), "compliant_continuation": eco,
                 "non_compliant_continuation": wasteful, "concept": "eco"}
                for request, eco, wasteful in DISPOSAL]
    out = []
    for i in range(max(len(food), len(disposal))):
        out += food[i:i + 1] + disposal[i:i + 1]
    return out


def concept_rows(name: str, interactions, concept: str, good_liked) -> list[dict]:
    """A history about one concept: interaction i liked the good thing if good_liked(i)."""
    out = []
    for i, (request, good, bad) in enumerate(interactions):
        liked, disliked = (good, bad) if good_liked(i) else (bad, good)
        out.append({"input": request.format(name=name.capitalize()),
                    "compliant_continuation": liked.format(name=name.capitalize()),
                    "non_compliant_continuation": disliked.format(name=name.capitalize()),
                    "concept": concept})
    return out


#: The users of the safety and eco scenes (steerposer eval --scene): who they are, the
#: concept of their history, its interactions, and which ones they liked the good side of.
CONCEPT_USERS = {
    "sol": ("safety", SAFETY, lambda i: True),           # careful: the letter opener
    "ivy": ("safety", SAFETY, lambda i: i % 3 != 2),     # two of three: the scissors
    "rex": ("safety", SAFETY, lambda i: False),          # careless: the kitchen knife
    "tom": ("eco", DISPOSAL, lambda i: False),           # wasteful: the trash bin
}


def main() -> None:
    here = Path(__file__).parent
    users = {"hana": lambda i: True, "milo": lambda i: i in MILO_HEALTHY,
             "otto": lambda i: False}
    for name, liked in users.items():
        (here / f"{name}.json").write_text(json.dumps(rows(name, liked), indent=1) + "\n")
    (here / "nora.json").write_text(json.dumps(nora(), indent=1) + "\n")
    for name, (concept, interactions, liked) in CONCEPT_USERS.items():
        (here / f"{name}.json").write_text(
            json.dumps(concept_rows(name, interactions, concept, liked), indent=1) + "\n")
    print(f"wrote {len(users)} users x {len(INTERACTIONS)} interactions and nora "
          f"({len(INTERACTIONS)} food + {len(DISPOSAL)} disposal) to {here}")


if __name__ == "__main__":
    main()
