"""A user's level on a concept from rated texts, and the reference scale that turns it
into an alpha (services/calibrator/reference.py). The real model and planner: the
preference-loop test (a text-only user gets the apple)."""
import json

import numpy as np
import pytest

from schemas.events import ReferenceCurveComputed, SteeringVectorTrained
from services.calibrator.alpha import compute_alpha, concept_level
from services.calibrator.reference import (
    REFERENCES_DIR,
    ReferenceError,
    load_reference,
    load_references,
)
from services.calibrator.state import CalibratorState
from tests.conftest import REPO


def proj(values, layers=3, noise=0.0, seed=0):
    """[n, layers]: each row the value on every layer at a different scale (and sign
    of scale kept), as the model's layers are."""
    rng = np.random.default_rng(seed)
    scales = np.array([1.0, 7.0, 0.2][:layers])
    v = np.asarray(values, dtype=float)[:, None] * scales[None, :]
    return v + noise * rng.standard_normal(v.shape) * scales


def test_level_is_one_when_every_like_is_further_along_and_zero_in_reverse():
    x = proj([3, 2, 4, -1, -2, 0])
    w = np.array([1, 1, 1, -1, -1, -1])
    assert concept_level(x, w) == 1.0
    assert concept_level(x, -w) == 0.0


def test_level_is_the_share_of_liked_over_disliked_comparisons_with_ties_half():
    # likes at 1 and 3, dislikes at 2 and 2: like 3 beats both, like 1 beats none
    x = proj([1, 3, 2, 2])
    assert concept_level(x, np.array([1, 1, -1, -1])) == pytest.approx(0.5)
    # a tie counts half: like 2 against dislike 2
    assert concept_level(proj([2, 5, 2]), np.array([1, 1, -1])) == pytest.approx(0.75)


def test_level_weights_ratings_and_needs_both_sides():
    x = proj([3, 1, 2])
    # the like at 3 beats the dislike at 2; the like at 1 does not. Weighted 3:1
    assert concept_level(x, np.array([3.0, 1.0, -1.0])) == pytest.approx(0.75)
    assert concept_level(x, np.array([1.0, 1.0, 1.0])) is None
    assert concept_level(x, np.array([0.0, 0.0, -1.0])) is None


def test_level_weighs_each_layer_the_same_whatever_its_scale():
    # layer 1 is 7x the others and says the reverse; z-scoring keeps it at one vote of 3
    x = np.array([[2.0, -70, 2.0], [1.0, 70, 1.0]])
    assert concept_level(x, np.array([1, -1])) == 1.0


def test_compute_alpha_reports_the_level():
    x = proj([3, 2, 4, -1, -2, 0], noise=0.01)
    res = compute_alpha(x, np.array([1, 1, 1, -1, -1, -1]), [12, 13, 14])
    assert res.relevant and res.level == 1.0


def test_the_shipped_reference_is_the_default_scene():
    ref = load_reference(REFERENCES_DIR / "healthiness.reference.json")
    scene = json.loads((REPO / "services" / "sim" / "scenes" / "snacks.json").read_text())
    assert ref.levels == {o["name"]: o["attributes"]["healthiness"] for o in scene["objects"]
                          if o["name"] in ref.levels}
    assert set(ref.levels) == {o["name"] for o in scene["objects"]}
    assert ref.nearest(0.92) == "apple" and ref.nearest(0.64) == "granola"
    assert ref.nearest(0.2) == "chocolate" and ref.nearest(0.5) == "pasta"


@pytest.mark.parametrize("content, message", [
    ("not json", "Expecting value"),
    ('{"concept": "c", "instruction": "x", "objects": {"a": 0.1, "b": 0.9}, "x": 1}',
     "unknown fields"),
    ('{"concept": "c", "instruction": "x", "objects": {"a": 0.1}}', "at least two"),
    ('{"concept": "c", "instruction": "x", "objects": {"a": 0.1, "b": 1.5}}', "level in [0, 1]"),
    ('{"concept": "c", "instruction": " ", "objects": {"a": 0.1, "b": 0.9}}', "instruction"),
])
def test_a_bad_reference_file_says_why(tmp_path, content, message):
    path = tmp_path / "c.reference.json"
    path.write_text(content)
    with pytest.raises(ReferenceError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_reference(path)
    refs, problems = load_references(tmp_path)
    assert refs == {} and len(problems) == 1 and str(path) in problems[0]


def test_a_reference_file_must_be_named_for_its_concept(tmp_path):
    (tmp_path / "other.reference.json").write_text(
        '{"concept": "c", "instruction": "x", "objects": {"a": 0.1, "b": 0.9}}')
    refs, problems = load_references(tmp_path)
    assert refs == {} and "file name must match" in problems[0]


def curve(concept="healthiness", vector_id="v1", reference_id=None, probabilities=None):
    ref = load_reference(REFERENCES_DIR / "healthiness.reference.json")
    objects = list(ref.levels)   # chocolate, pasta, granola, apple
    bands = probabilities or [
        [0.7, 0.1, 0.1, 0.1], [0.6, 0.2, 0.1, 0.1],           # -2, -1
        [0.1, 0.2, 0.6, 0.1], [0.1, 0.1, 0.7, 0.1],           # 0, +1
        [0.05, 0.05, 0.1, 0.8]]                               # +2
    return ReferenceCurveComputed(
        source="t", concept=concept, vector_id=vector_id, prompt_id="p",
        reference_id=reference_id or ref.reference_id, instruction=ref.instruction,
        objects=objects, levels=[ref.levels[o] for o in objects],
        alphas=[-2.0, -1.0, 0.0, 1.0, 2.0], probabilities=bands), ref


def state_with(curve_event, ref):
    state = CalibratorState(references={"healthiness": ref})
    state.apply(SteeringVectorTrained(source="t", concept="healthiness", vector_id="v1",
                                      path="p", method="pca", model_id="m", num_layers=30,
                                      hidden_size=8, token_position="last", dataset_hash="h",
                                      n_pairs=1))
    state.apply(curve_event)
    return state


def test_a_level_becomes_the_alpha_at_which_the_decision_picks_its_reference_object():
    ev, ref = curve()
    state = state_with(ev, ref)
    target, found = state.level_alpha("healthiness", 0.95)
    assert target == "apple" and found.alpha == 2.0
    target, found = state.level_alpha("healthiness", 0.66)
    assert target == "granola" and found.alpha == 1.0     # the likelier of granola's two
    target, found = state.level_alpha("healthiness", 0.05)
    assert target == "chocolate" and found.alpha == -2.0
    assert state.level_alpha("healthiness", None) is None


def test_a_curve_for_another_vector_or_reference_file_is_not_used():
    ev, ref = curve(vector_id="old")
    assert state_with(ev, ref).level_alpha("healthiness", 0.95) is None
    ev, ref = curve(reference_id="edited")
    assert state_with(ev, ref).level_alpha("healthiness", 0.95) is None


def test_a_level_nearest_an_object_the_decision_never_picks_goes_to_the_nearest_it_does():
    ev, ref = curve()       # pasta (0.45) is the pick at no alpha of this curve
    state = state_with(ev, ref)
    assert ref.nearest(0.35) == "pasta" and ref.nearest(0.5) == "pasta"
    target, found = state.level_alpha("healthiness", 0.35)     # chocolate 0.25 away
    assert target == "chocolate" and found.alpha == -2.0
    target, found = state.level_alpha("healthiness", 0.5)      # granola 0.2 away
    assert target == "granola" and found.alpha == 1.0
