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
