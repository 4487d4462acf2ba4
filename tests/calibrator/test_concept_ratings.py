"""Users with several concepts: a rating that names its concept teaches that concept only
(no model, no bus: synthetic projections; the real model's run is in
test_calibrator_model.py)."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from schemas.events import ProjectionsComputed, SteeringVectorTrained
from services.calibrator.state import CalibratorState
from steerposer.cli_errors import CliError
from steerposer.rated_pairs import import_events, load_rated_pairs
from tests.conftest import REPO

LAYERS = list(range(12, 24))


def vector(concept: str) -> SteeringVectorTrained:
    return SteeringVectorTrained(source="llm_steer", concept=concept, vector_id=f"{concept}-v1",
                                 path="x", method="pca", model_id="m", num_layers=30,
                                 hidden_size=8, token_position="last", dataset_hash="h",
                                 n_pairs=2)


def pairs(kind: str, n: int, concept: str | None) -> list[dict]:
    out = [{"input": f"{kind} request {i}", "compliant_continuation": f"{kind} liked {i}",
            "non_compliant_continuation": f"{kind} disliked {i}"} for i in range(n)]
    return [dict(p, concept=concept) for p in out] if concept else out


def projection(text: str, concept: str) -> np.ndarray:
    """Synthetic projections: on a pair's own concept the liked text is higher (food
    liked = junk, so healthiness lower); the other concept's axis sees the disposal
    texts as very high, whatever the rating, which is what would contaminate it."""
    kind = text.split()[0]
    liked = " liked " in text
    # the same text gets the same projections whoever rated it, as from the model
    seed = int(hashlib.sha256(f"{concept}/{text}".encode()).hexdigest()[:8], 16)
    base = np.random.default_rng(seed).normal(0, 0.3, 30)
    if concept == "healthiness" and kind == "food":
        return base + (-1.0 if liked else 1.0)
    if concept == "eco" and kind == "disposal":
        return base + (1.0 if liked else -1.0)
    return base + (3.0 if kind == "disposal" and liked else 0.0)


def build(user_pairs: dict[str, list[dict]]) -> CalibratorState:
    """Every rating of every user, with projections on every concept (so the test sees
    what the state chooses to use, not what was projected)."""
    state = CalibratorState()
    state.apply(vector("healthiness"))
    state.apply(vector("eco"))
    for user, items in user_pairs.items():
        for ev in import_events(user, items):
            state.apply(ev)
            for concept in ("healthiness", "eco"):
                p = projection(ev.continuation, concept)
                state.apply(ProjectionsComputed(
                    source="calibrator", user_id=user, rating_event_id=ev.event_id,
                    concept=concept, vector_id=f"{concept}-v1", layer_ids=list(range(30)),
                    first=p.tolist()))
    return state


def summary(res):
    return (res.alpha, res.relevant, res.separation, res.level, res.n_liked, res.n_disliked)


def test_a_tagged_history_gives_each_concept_the_alpha_of_its_own_ratings():
    food, disposal = pairs("food", 12, "healthiness"), pairs("disposal", 10, "eco")
    mixed = [p for pair in zip(food, disposal, strict=False) for p in pair] + food[10:]
    state = build({"nora": mixed, "food_only": food, "disposal_only": disposal})
    for concept, alone in (("healthiness", "food_only"), ("eco", "disposal_only")):
        got, want = state.alpha("nora", concept), state.alpha(alone, concept)
        assert got is not None and want is not None
        assert got.relevant and got.n_ratings == want.n_ratings
        # the same ratings, the same projections: the same alpha, exactly
        assert summary(got) == pytest.approx(summary(want))
    assert state.alpha("nora", "healthiness").alpha < 0 < state.alpha("nora", "eco").alpha


def test_without_tags_the_other_concepts_ratings_move_the_alpha():
    """The control: the same history untagged counts every rating for every concept, and
    the disposal texts (high on the healthiness axis when liked) pull healthiness."""
    food, disposal = pairs("food", 12, None), pairs("disposal", 10, None)
    state = build({"nora": food + disposal, "food_only": food})
    got, want = state.alpha("nora", "healthiness"), state.alpha("food_only", "healthiness")
    assert got.n_ratings == 44 and want.n_ratings == 24
    assert got.alpha != pytest.approx(want.alpha)


def test_a_middling_user_whose_ratings_name_the_concept_is_relevant_at_their_level():
    """Liked the eco-friendly side two times in three: likes and dislikes overlap, so the
    separation test alone calls eco irrelevant; the ratings say they are about eco, so the
    concept is relevant and the level (between 0.5 and 1) says how far along it they are."""
    def middling(concept):
        out = []
        for i, p in enumerate(pairs("disposal", 24, concept)):
            if i % 3 == 2:   # the wasteful side liked
                p = dict(p, compliant_continuation=p["non_compliant_continuation"],
                         non_compliant_continuation=p["compliant_continuation"])
            out.append(p)
        return out
    state = build({"named": middling("eco"), "unnamed": middling(None)})
    state.min_separation = 1.0   # these projections separate more cleanly than the model's
    named, unnamed = state.alpha("named", "eco"), state.alpha("unnamed", "eco")
    assert summary(named)[2:] == pytest.approx(summary(unnamed)[2:])   # same evidence
    assert abs(unnamed.separation) < state.min_separation and not unnamed.relevant
    assert named.relevant and named.reason == "" and named.alpha > 0
    assert 0.55 < named.level < 0.85


def test_a_tagged_rating_is_projected_and_republished_for_its_concept_only():
    state = CalibratorState()
    state.apply(vector("healthiness"))
    state.apply(vector("eco"))
    tagged, untagged = import_events("nora", pairs("disposal", 1, "eco") + pairs("food", 1, None))[::2]
    changed, _ = state.apply(tagged)
    assert changed == {("nora", "eco")}
    changed, _ = state.apply(untagged)
    assert changed == {("nora", "eco"), ("nora", "healthiness")}
    assert [r.event_id for r in state.missing_projections("healthiness")] == [untagged.event_id]
    assert {r.event_id for r in state.missing_projections("eco")} == {tagged.event_id,
                                                                       untagged.event_id}


def test_import_ids_are_unchanged_without_a_concept_and_differ_with_one():
    plain = pairs("food", 2, None)
    ids = [e.event_id for e in import_events("u", plain)]
    assert ids == [e.event_id for e in import_events("u", json.loads(json.dumps(plain)))]
    tagged = import_events("u", plain, concept="healthiness")
    assert all(e.concept == "healthiness" for e in tagged)
    assert not {e.event_id for e in tagged} & set(ids)
    # a pair's own concept wins over the file's
    own = import_events("u", pairs("food", 1, "eco"), concept="healthiness")
    assert {e.concept for e in own} == {"eco"}


def test_a_rated_file_with_a_bad_concept_or_an_unknown_field_is_refused(tmp_path: Path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([dict(pairs("food", 1, None)[0], concept="../eco")]))
    with pytest.raises(CliError, match="not a concept name") as e:
        load_rated_pairs(bad)
    assert e.value.exit_code == 2
    typo = tmp_path / "typo.json"
    typo.write_text(json.dumps([dict(pairs("food", 1, None)[0], concpet="eco")]))
    with pytest.raises(CliError, match=r"unknown field\(s\) \['concpet'\]"):
        load_rated_pairs(typo)


def test_nora_covers_food_and_disposal_each_pair_tagged():
    items = load_rated_pairs(REPO / "datasets" / "users" / "nora.json")
    by = {c: [p for p in items if p["concept"] == c] for c in ("healthiness", "eco")}
    assert len(by["healthiness"]) + len(by["eco"]) == len(items)
    assert len(by["healthiness"]) >= 20 and len(by["eco"]) >= 20
