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


def model(prior=None, first_bonus=3.0, request_bonus=None, any_steering=None):
    """Score = first-listed bonus + a name prior + what the request says + alpha * h
    (+ |alpha| * any_steering[name]: what steering either way does to a name)."""
    prior = prior or {}
    request_bonus = request_bonus or {}
    any_steering = any_steering or {}
    health = {"chocolate": -1.0, "pasta": -0.2, "granola": 0.3, "apple": 1.0}

    def score(prompt, option, request):
        name = option.strip()
        a = request.steering.alpha.get("healthiness", 0.0)
        s = prior.get(name, 0.0) + health[name] * a + abs(a) * any_steering.get(name, 0.0)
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
    contrastive = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0, contrast=0.8,
                                                               rotations=2))
    assert plain.decide("cocoa please", OBJECTS, steered)[0] == "pasta"
    assert contrastive.decide("cocoa please", OBJECTS, steered)[0] == "apple"
    assert contrastive.decide("cocoa please", OBJECTS, Steering(
        alpha={"healthiness": -0.5}))[0] == "chocolate"
    # one request: the steered and the unsteered rows in one batch
    calls = contrastive.calls
    contrastive.decide("more cocoa", OBJECTS, steered)
    assert contrastive.calls == calls + 1


def test_antisymmetric_scoring_cancels_what_steering_either_way_does():
    # any strong steering lifts "pasta" (a rare name, as "compost bin" in the eco scene):
    # the plain contrast follows it at both signs, the antisymmetric part does not
    lm = model(first_bonus=0.0, any_steering={"pasta": 2.0})
    contrast = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0, contrast=0.9))
    odd = DecisionScorer(lm, TEMPLATE, DecisionScoring(calibration=0, contrast=0.9,
                                                       antisymmetric=1.0, gain=3.0))
    up, down = Steering(alpha={"healthiness": 1.5}), Steering(alpha={"healthiness": -1.5})
    assert contrast.decide("a snack", OBJECTS, up)[0] == "pasta"
    assert contrast.decide("a snack", OBJECTS, down)[0] == "pasta"
    assert odd.decide("a snack", OBJECTS, up)[0] == "apple"
    assert odd.decide("a snack", OBJECTS, down)[0] == "chocolate"
    # the steering, its mirror and the unsteered rows: one batch, 3 x 4 orders
    before = len(lm.requests)
    odd.decide("another snack", OBJECTS, up)
    rows = lm.requests[before:]
    assert len(rows) == 12
    assert sorted({r.steering.alpha.get("healthiness", 0.0) for r in rows}) == [-1.5, 0.0, 1.5]
    # unsteered, the prior decides (here the request's own word)
    lm2 = model(first_bonus=0.0, request_bonus={"fruit": ("granola", 1.0)})
    assert DecisionScorer(lm2, TEMPLATE, DEFAULT_SCORING).decide(
        "fruit", OBJECTS, Steering())[0] == "granola"
    assert DEFAULT_SCORING.antisymmetric > 0.5 and DEFAULT_SCORING.rotations is None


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
    # the default: 3 alphas and their 3 mirrors (the whole steering negated, as the
    # planner's own decision at that steering would) x every order (4); the unsteered
    # rows besides. A symmetric grid of alphas is its own mirror but for the base.
    steerings = [r.steering for r in lm.requests if not r.steering.is_zero()]
    assert len(steerings) == 24
    assert {s.alpha.get("eco") for s in steerings} == {0.5, -0.5}
    assert sorted({s.alpha.get("healthiness", 0.0) for s in steerings}) == [-2.0, 0.0, 2.0]
    # the curve at a steering is what the decision at that steering gives
    decided = scorer.decide("a snack", OBJECTS, Steering(alpha={"eco": 0.5, "healthiness": 2.0}))
    assert max(decided[1], key=decided[1].get) == max(curve[2], key=curve[2].get)
    assert abs(decided[1]["apple"] - curve[2]["apple"]) < 1e-9


def test_a_zero_alpha_is_scored_as_the_unsteered_decision_with_no_extra_rows():
    # a user whose learned alpha is 0 (and its mirror, -0.0) asks for nothing the
    # unsteered rows do not already give
    plain, zero = model(first_bonus=0.0), model(first_bonus=0.0)
    unsteered = DecisionScorer(plain, TEMPLATE).decide("a snack", OBJECTS, Steering())
    learned_zero = DecisionScorer(zero, TEMPLATE).decide(
        "a snack", OBJECTS, Steering(alpha={"healthiness": 0.0}))
    assert learned_zero == unsteered
    assert len(zero.requests) == len(plain.requests) == len(rotations(OBJECTS, True))


def test_a_curve_in_pieces_is_the_same_curve():
    """The calibrator's curves go to llm_steer in pieces of ``max_rows`` (so a robot's
    decision waits one piece, not the whole curve); the pieces give the same numbers."""
    whole_lm, pieces_lm = model(first_bonus=0.0), model(first_bonus=0.0)
    batches: list[int] = []
    real = pieces_lm.choose_batch

    def counting(request):
        batches.append(len(request.rows))
        return real(request)
    pieces_lm.choose_batch = counting
    alphas = [-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0]
    whole = DecisionScorer(whole_lm, TEMPLATE).curve("a snack", OBJECTS, "healthiness", alphas)
    pieces = DecisionScorer(pieces_lm, TEMPLATE, max_rows=12).curve(
        "a snack", OBJECTS, "healthiness", alphas)
    assert pieces == whole
    # 7 steerings (a symmetric grid is its own mirror; 0 is the unsteered one) x 4 orders
    assert batches == [12, 12, 4]
