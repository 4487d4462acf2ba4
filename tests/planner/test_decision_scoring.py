"""The decision's scoring (services/planner/decision.py) with a scripted model.

The real model's behaviour is measured by bench/bench_decision.py and the slow tests;
here the arithmetic: rotations cancel a first-listed bias, calibration cancels a name's
request-independent prior, the curve steers one concept and keeps the others.
"""
from __future__ import annotations

import re

from schemas.llm import Steering
from services.planner.decision import (
    DEFAULT_SCORING,
    DecisionScorer,
    DecisionScoring,
    rotations,
)
from services.planner.llm_client import ScriptedLanguageModel
from services.planner.lmps import load_prompt

TEMPLATE = load_prompt("decision")[0].rstrip("\n")
OBJECTS = ["chocolate", "apple", "granola", "pasta"]


def listed(prompt: str) -> list[str]:
    return [o.strip() for o in re.search(r"\(([^)]*)\)", prompt).group(1).split(",")]


def model(prior=None, first_bonus=3.0, request_bonus=None):
    """Score = first-listed bonus + a name prior + what the request says + alpha * h."""
    prior = prior or {}
    request_bonus = request_bonus or {}
    health = {"chocolate": -1.0, "pasta": -0.2, "granola": 0.3, "apple": 1.0}

    def score(prompt, option, request):
        name = option.strip()
        s = prior.get(name, 0.0) + health[name] * request.steering.alpha.get("healthiness", 0.0)
        if listed(prompt)[0] == name:
            s += first_bonus
        for word, (obj, bonus) in request_bonus.items():
            if word in prompt and obj == name:
                s += bonus
        return s
    return ScriptedLanguageModel(lambda p, r: "", score)


def test_rotations_list_every_object_first_once():
    rots = rotations(OBJECTS, True)
    assert sorted(r[0] for r in rots) == sorted(OBJECTS)
    assert all(sorted(r) == sorted(OBJECTS) for r in rots)
    assert rotations(OBJECTS, False) == [OBJECTS]
    # two evenly spaced orders: each object at opposite positions
    assert rotations(OBJECTS, True, 2) == [OBJECTS, OBJECTS[2:] + OBJECTS[:2]]
    assert len(rotations(OBJECTS[:2], True, 2)) == 2 and len(rotations(OBJECTS, True, 9)) == 4


def test_contrast_cancels_what_this_request_thinks_of_a_name():
    # "cocoa" makes this phrasing favour pasta whatever the steering; the steering's
    # change of each name (alpha * h) is what the contrastive score keeps
    lm = model(first_bonus=0.0, request_bonus={"cocoa": ("pasta", 1.0)})
    steered = Steering(alpha={"healthiness": 0.5})
    plain = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0))
    contrastive = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0, contrast=0.8))
    assert plain.decide("cocoa please", OBJECTS, steered)[0] == "pasta"
    assert contrastive.decide("cocoa please", OBJECTS, steered)[0] == "apple"
    assert contrastive.decide("cocoa please", OBJECTS, Steering(
        alpha={"healthiness": -0.5}))[0] == "chocolate"
    # one request: the steered and the unsteered rows in one batch
    calls = contrastive.calls
    contrastive.decide("more cocoa", OBJECTS, steered)
    assert contrastive.calls == calls + 1
    assert DEFAULT_SCORING.contrast > 0 and DEFAULT_SCORING.rotations == 2


def test_order_debiasing_cancels_a_first_listed_bias():
    lm = model(request_bonus={"cocoa": ("pasta", 1.0)})
    plain = DecisionScorer(lm, TEMPLATE, DecisionScoring(debias_order=False, calibration=0))
    debiased = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0))
    for order in (OBJECTS, OBJECTS[1:] + OBJECTS[:1], OBJECTS[2:] + OBJECTS[:2]):
        # the bias decides the plain decision; the request decides the debiased one
        assert plain.decide("cocoa please", order, Steering())[0] == order[0]
        assert debiased.decide("cocoa please", order, Steering())[0] == "pasta"


def test_calibration_cancels_a_name_prior_but_not_the_request():
    lm = model(prior={"chocolate": 2.0}, request_bonus={"fruit": ("apple", 1.0)})
    raw = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0))
    calibrated = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=1.0))
    assert raw.decide("some fruit", OBJECTS, Steering())[0] == "chocolate"
    assert calibrated.decide("some fruit", OBJECTS, Steering())[0] == "apple"
    # the content-free baseline is asked once per listed order, then cached
    calls = calibrated.calls
    calibrated.decide("more fruit", OBJECTS, Steering())
    assert calibrated.calls == calls + 1


def test_the_curve_moves_one_concept_and_keeps_the_others():
    lm = model(first_bonus=0.0)
    scorer = DecisionScorer(lm, TEMPLATE)
    curve = scorer.curve("a snack", OBJECTS, "healthiness", [-2.0, 0.0, 2.0],
                         Steering(alpha={"eco": 0.5, "healthiness": 1.0}))
    assert max(curve[0], key=curve[0].get) == "chocolate"
    assert max(curve[2], key=curve[2].get) == "apple"
    assert all(abs(sum(p.values()) - 1) < 1e-9 for p in curve)
    # 3 alphas x the default's 2 orders steered; unsteered: the contrast rows and the
    # content-free baseline
    steerings = [r.steering for r in lm.requests if not r.steering.is_zero()]
    assert len(steerings) == 6
    assert {s.alpha.get("eco") for s in steerings} == {0.5}
    assert sorted({s.alpha.get("healthiness", 0.0) for s in steerings}) == [-2.0, 0.0, 2.0]
