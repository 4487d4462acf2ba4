"""Alpha on the real default model: the demo users and the paper's own users."""
import json
from pathlib import Path

import numpy as np
import pytest

from schemas.llm import ProjectItem
from services.calibrator.alpha import compute_alpha
from tests.conftest import REPO, SHARED_DATASETS

pytestmark = pytest.mark.slow


def alpha_for(engine, path: Path):
    pairs = json.loads(path.read_text())
    items, weights = [], []
    for p in pairs:
        items += [ProjectItem(query=p["input"], continuation=p["compliant_continuation"]),
                  ProjectItem(query=p["input"], continuation=p["non_compliant_continuation"])]
        weights += [1.0, -1.0]
    projected = engine.project(items, ["healthiness"])
    x = np.array([[lp.first for lp in it.projections[0].layers] for it in projected])
    layers = engine.layers
    return compute_alpha(x[:, layers], np.array(weights), layers)


def test_demo_users_get_alphas_in_the_expected_order(steer_engine):
    users = {u: alpha_for(steer_engine, REPO / "datasets" / "users" / f"{u}.json")
             for u in ("hana", "milo", "otto")}
    hana, milo, otto = (users[u].alpha for u in ("hana", "milo", "otto"))
    assert hana > milo > otto
    assert hana > 0 > otto
    assert all(users[u].relevant for u in users)


@pytest.mark.skipif(not SHARED_DATASETS.exists(), reason="../shared/datasets/steerposer absent")
def test_paper_table_ii_order_holds_on_the_papers_own_users(steer_engine):
    files = {"sammy": "sammy_rated_interactions.json", "aakash": "aakash_interactions.json",
             "danelle": "dannelle_rated_interactions.json"}
    a = {u: alpha_for(steer_engine, SHARED_DATASETS / f).alpha for u, f in files.items()}
    # the paper: +1.38 / +0.73 / -1.05 (on its 7B model)
    assert a["sammy"] > a["aakash"] > a["danelle"]
    assert a["sammy"] > 0 > a["danelle"]


def nora_state(engine, eco_vector):
    """Calibrator states from nora's history on the real model: ``tagged`` holds nora
    (food and disposal pairs, each naming its concept) and the same pairs split into a
    food-only and a disposal-only user; ``untagged`` holds nora's pairs without tags."""
    from schemas.events import ProjectionsComputed
    from services.calibrator.state import CalibratorState
    from steerposer.rated_pairs import import_events, load_rated_pairs

    pairs = load_rated_pairs(REPO / "datasets" / "users" / "nora.json")
    texts = {(p["input"], c) for p in pairs
             for c in (p["compliant_continuation"], p["non_compliant_continuation"])}
    order = sorted(texts)
    engine.vectors["eco"] = eco_vector
    try:
        projected = engine.project([ProjectItem(query=q, continuation=c) for q, c in order],
                                   ["healthiness", "eco"])
    finally:
        del engine.vectors["eco"]
    by_text = dict(zip(order, projected, strict=True))

    def build(users):
        state = CalibratorState()
        for concept, vec in (("healthiness", engine.vectors["healthiness"]), ("eco", eco_vector)):
            state.update_vector(concept, vec.vector_id, vec.num_layers, engine.layers)
        for user, items in users.items():
            for ev in import_events(user, items):
                state.apply(ev)
                for cp in by_text[(ev.query, ev.continuation)].projections:
                    state.apply(ProjectionsComputed.from_layers(
                        cp.layers, source="calibrator", user_id=user, rating_event_id=ev.event_id,
                        concept=cp.concept, vector_id=cp.vector_id))
        return state

    tagged = build({"nora": pairs,
                    "nora_food": [p for p in pairs if p["concept"] == "healthiness"],
                    "nora_disposal": [p for p in pairs if p["concept"] == "eco"]})
    untagged = build({"nora": [{k: v for k, v in p.items() if k != "concept"} for p in pairs]})
    return tagged, untagged


def test_food_and_disposal_ratings_give_two_alphas_each_from_its_own_ratings(steer_engine):
    """nora likes junk food and careful disposal (datasets/users/nora.json): one history,
    a healthiness and an eco alpha, each what that concept's ratings alone give."""
    from services.llm_steer.engine import builtin_dataset
    from services.llm_steer.vectors import train_vector

    pairs, digest, _ = builtin_dataset("eco")
    eco = train_vector(steer_engine.lm, "eco", pairs, dataset_hash=digest,
                       position=steer_engine.settings.builtin_token_position)
    tagged, untagged = nora_state(steer_engine, eco)
    health, green = tagged.alpha("nora", "healthiness"), tagged.alpha("nora", "eco")
    for got, alone in ((health, tagged.alpha("nora_food", "healthiness")),
                       (green, tagged.alpha("nora_disposal", "eco"))):
        assert got.relevant, got.reason
        assert (got.alpha, got.separation, got.level, got.n_ratings) == \
            (alone.alpha, alone.separation, alone.level, alone.n_ratings)
    assert health.n_ratings == 72 and green.n_ratings == 48
    assert health.alpha < 0 < green.alpha          # junk food, careful disposal
    # untagged, every rating counts for both concepts (what the tags prevent)
    assert untagged.alpha("nora", "healthiness").n_ratings == 120
