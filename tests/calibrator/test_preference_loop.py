"""The preference loop end to end on the real stack: a new user's ratings of the robot's
own episodes bring the robot to what they like, and so do a user's imported texts
(issue 12).

Every service runs as a real process (event_log, llm_steer on the default model, the
PyBullet sim, calibrator, planner) on a loopback router. The user has no history; they
rate each pick (like only the favourite), then ask without rating. The full three-user,
10-ask version is `steerposer eval loop` (docs/results.md); this is its shortest honest
form, within the suite's time.
"""
from __future__ import annotations

import pytest

from steerposer.eval import plan, stack
from steerposer.eval.loop import run_loop, to_json
from steerposer.eval.runner import EvalRunner, new_tag

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1500)]


def test_five_rated_episodes_bring_an_apple_lover_the_apple(bus, service, data_dir,
                                                            steer_engine, model_cache_dir):
    import shutil

    # the session's built-in healthiness vector, instead of training all three on start
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    llm_env = {"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
               "STEERPOSER_LLM_TRAIN_ON_START": "false"}
    service("event_log", alive="event_log", bus=bus)
    service("services.llm_steer", env=llm_env, alive="llm_steer", bus=bus, timeout=900)
    service("services.sim", alive="sim", bus=bus, timeout=120)
    service("services.planner", alive="planner", bus=bus, timeout=120)
    service("services.calibrator", alive="calibrator", bus=bus, timeout=300)

    tag = new_tag()
    users, stopped = run_loop(bus, tag, favourites=("apple",), train=4, test=2,
                              episode_timeout=600, progress=False)
    assert stopped is None
    doc = to_json(users, 4, 2)["users"][0]
    steps = doc["steps"]
    train = [s for s in steps if s["phase"] == "train"]
    # what a failure shows: each ask's pick, the alpha it ran with, the rating, the alpha after
    trace = [(s["phrasing"], s["chosen"], s["alpha_before"], s["rating"], s["alpha_after"])
             for s in steps]
    # every rating was taken in, and each changed what steers: the alpha after a rating
    # is the episode search's (a dislike moves away from the disliked pick)
    assert all(s["rate_to_alpha_s"] is not None for s in train), trace
    assert all(s["success"] for s in steps), steps
    assert doc["first_favourite_at"] is not None and doc["first_favourite_at"] <= 4, trace
    hits, asks = doc["test_hits"], doc["test_asks"]
    assert asks == 2 and hits == 2, trace
    # the alpha the test asks ran with is the one learned from the ratings
    assert steps[-1]["alpha_before"] == train[-1]["alpha_after"] > 1.0

    # A user with only imported texts (hana: likes the healthier text in nearly every
    # pair) is steered by their level on the concept's reference scale: the alpha at
    # which the decision picks the apple, not the paper's bounded +0.8 (granola's band).
    _, vector = stack.ensure_vector(bus, plan.CONCEPT)
    hana = stack.ensure_user_alpha(bus, "hana", plan.CONCEPT, vector.vector_id, timeout=600)
    assert hana.method == "text_level", hana
    assert hana.reference_object == "apple" and hana.text_level > 0.8, hana
    assert hana.alpha >= 1.5 > hana.text_alpha, hana
    spec = plan.users_plan(1, 0, users=("hana",), conditions=("steered",))[0]
    closed = EvalRunner(bus, f"{tag}-texts", episode_timeout=600, progress=False).run_one(spec).closed
    assert closed is not None and closed.success, closed
    assert closed.chosen_object == "apple" and closed.alpha[plan.CONCEPT] == hana.alpha, closed
