"""The decision-format concept pairs (datasets/concepts/make_decision_pairs.py) and eco's
narrative pairs (make_eco_pairs.py): the shipped files are the generators', and they keep
to what their docstrings promise."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from services.llm_steer.engine import BUILTIN_DATASETS, builtin_dataset
from services.sim.scene import load_scene


def _generator(name: str = "make_decision_pairs"):
    """A dataset generator of datasets/concepts/, loaded from its file."""
    spec = importlib.util.spec_from_file_location(name, BUILTIN_DATASETS / f"{name}.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_shipped_decision_files_are_what_the_generator_writes():
    gen = _generator()
    for path, pairs in ((gen.OUT, gen.pairs()), (gen.ECO_OUT, gen.eco_pairs())):
        assert json.loads(Path(path).read_text(encoding="utf-8")) == pairs, path


def test_the_eco_vector_trains_on_its_narrative_and_decision_pairs():
    pairs, _, paths = builtin_dataset("eco")
    assert [p.name for p in paths] == ["eco.json", "eco.decision.json"]
    assert len(pairs) == len(json.loads(paths[0].read_text())) + len(
        json.loads(paths[1].read_text()))


def test_eco_decision_pairs_name_nothing_of_the_eco_scene_and_keep_compost_off_both_ends():
    gen = _generator()
    scene = load_scene("eco")
    scene_words = {o.name.replace("_", " ") for o in scene.objects}
    pairs = gen.eco_pairs()
    template = (BUILTIN_DATASETS.parents[1] / "services" / "planner" / "prompts"
                / "decision_put.txt").read_text().rstrip("\n")
    head = template.split("{request}")[0]
    recycling = {c for k, (_, cs) in gen.STREAMS.items() if k != "food" for c in cs}
    compost = set(gen.STREAMS["food"][1])
    landfill = set(gen.LANDFILL)
    sides: dict[str, set[str]] = {"compliant": set(), "non_compliant": set()}
    for p in pairs:
        text = json.dumps(p).lower()
        assert not any(w in text for w in scene_words), p
        assert p["input"].startswith(head), p["input"]      # the decision's own prompt
        good, bad = p["compliant_continuation"].strip(), p["non_compliant_continuation"].strip()
        assert good in recycling | compost and bad in landfill | recycling | compost, p
        listed = p["input"].rsplit("(", 1)[1].split(")")[0].split(", ")
        assert good in listed and bad in listed, p
        for side, c in (("compliant", good), ("non_compliant", bad)):
            sides[side].add("recycling" if c in recycling else "compost" if c in compost
                            else "landfill")
    # recycling only ever right, landfill only ever wrong, compost either
    assert sides == {"compliant": {"recycling", "compost"},
                     "non_compliant": {"landfill", "compost"}}


def test_the_shipped_eco_narrative_is_the_generators_and_names_no_scene_or_user_text():
    gen = _generator("make_eco_pairs")
    pairs = gen.pairs()
    assert json.loads(gen.OUT.read_text(encoding="utf-8")) == pairs
    assert len(pairs) == len(gen.WASTE) and gen.PARTS == ("waste",)
    scene_words = {o.name.replace("_", " ") for o in load_scene("eco").objects}
    users = BUILTIN_DATASETS.parent / "users"
    user_texts = {t for f in users.glob("*.json") for p in json.loads(f.read_text())
                  for t in (p["compliant_continuation"], p["non_compliant_continuation"])}
    for p in pairs:
        assert not any(w in json.dumps(p).lower() for w in scene_words), p
        assert p["compliant_continuation"] not in user_texts, p
        assert p["non_compliant_continuation"] not in user_texts, p
