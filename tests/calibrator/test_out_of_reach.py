"""A liked object that no alpha makes the robot pick is named to the user (real event log
and calibrator processes on a real router; the decision curves are recorded events, as a
replay sees them, so no model is needed).

The eco scene's compost-lover: a bottle goes into the trash bin below alpha 0 and the
recycling bin from 0 up, so liking the compost bin teaches no eco alpha. `steerposer
alpha` says so instead of leaving the user to wonder why their ratings do nothing; and a
compost-lover who was never given the compost bin, and disliked both bins the robot does
pick, is told that what they want is out of reach.
"""
from __future__ import annotations

import json

from schemas.events import (
    DecisionCurveComputed,
    EpisodeClosed,
    RatingSubmitted,
    SteeringVectorTrained,
    TaskRequested,
)
from services.calibrator.episode_alpha import DEFAULT_GRID
from tests.calibrator.test_calibrator_service import cli
from tests.helpers.waiting import wait_for

BINS = ["trash_bin", "compost_bin", "recycling_bin"]


def eco_rows():
    """trash below 0, recycling from 0 up; the compost bin is never the pick."""
    return [[0.6, 0.1, 0.3] if a < 0 else [0.3, 0.1, 0.6] for a in DEFAULT_GRID]


def rated_episode(bus, n: int, user: str, chosen: str, liked: bool) -> None:
    eid = f"ep-{n:04d}"
    ask = "put this bottle somewhere sensible"
    for event in (
        TaskRequested(source="cli", episode_id=eid, user_id=user, instruction=ask),
        EpisodeClosed(source="planner", episode_id=eid, user_id=user, instruction=ask,
                      chosen_object=chosen, grasped_object="bottle", success=True,
                      objects=BINS, attributes=["eco"], scene="eco"),
        DecisionCurveComputed(source="calibrator", episode_id=eid, user_id=user,
                              concept="eco", vector_id="eco-v1", prompt_id="d@1",
                              alphas=list(DEFAULT_GRID), objects=BINS,
                              probabilities=eco_rows()),
        RatingSubmitted(source="cli", user_id=user, episode_id=eid,
                        score=1.0 if liked else -1.0, query=ask,
                        continuation=f"The robot put the bottle in the {chosen}.",
                        origin="episode")):
        bus.publish(event)


def test_alpha_names_a_liked_object_that_no_alpha_picks(bus, service):
    service("event_log", alive="event_log", bus=bus)
    bus.publish(SteeringVectorTrained(source="llm_steer", concept="eco", vector_id="eco-v1",
                                      path="x", method="pca", model_id="m", num_layers=30,
                                      hidden_size=576, token_position="last",
                                      dataset_hash="h", n_pairs=10))
    # liked the compost bin twice (the unsteered pick once gave it), disliked the trash bin
    rated_episode(bus, 0, "cleo", "compost_bin", True)
    rated_episode(bus, 1, "cleo", "trash_bin", False)
    rated_episode(bus, 2, "cleo", "compost_bin", True)
    # and a user whose likes are all within reach
    rated_episode(bus, 3, "rae", "recycling_bin", True)
    # and one who was never given the compost bin: disliked both bins the robot picks
    rated_episode(bus, 4, "cato", "recycling_bin", False)
    rated_episode(bus, 5, "cato", "trash_bin", False)
    assert bus.flush(20)
    service("services.calibrator", alive="calibrator", bus=bus,
            env={"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0"})

    eco: dict = {}

    def episode_alpha_shown() -> bool:
        r = cli("alpha", "--user", "cleo", "--concept", "eco", "--json")
        got = json.loads(r.stdout)["concepts"] if r.returncode == 0 else []
        if got and got[0]["method"] == "episodes":
            eco.update(got[0])
        return bool(eco)

    assert wait_for(episode_alpha_shown, timeout=60, step=0.5), "no alpha from episodes"
    assert eco["out_of_reach"] == ["compost_bin"]
    assert eco["alpha"] >= 0          # the dislike of the trash bin still counts
    assert eco["episodes_explained"] == 1 and eco["episodes_rated"] == 3

    r = cli("alpha", "--user", "cleo", "--concept", "eco")
    assert r.returncode == 0, r.stderr
    assert ("you liked compost_bin, but the robot picks it at no eco alpha for those "
            "requests") in r.stdout, r.stdout

    r = cli("alpha", "--user", "rae", "--concept", "eco", "--json")
    rae = json.loads(r.stdout)["concepts"][0]
    assert rae["method"] == "episodes" and rae["out_of_reach"] == [] and rae["alpha"] >= 0
    assert "you liked" not in cli("alpha", "--user", "rae", "--concept", "eco").stdout

    r = cli("alpha", "--user", "cato", "--concept", "eco", "--json")
    cato = json.loads(r.stdout)["concepts"][0]
    assert cato["method"] == "episodes" and cato["out_of_reach"] == []
    assert cato["all_disliked"] == ["recycling_bin", "trash_bin"]
    assert rae["all_disliked"] == [] and eco["all_disliked"] == []
    out = cli("alpha", "--user", "cato", "--concept", "eco").stdout
    assert ("you disliked every object the robot picks for those requests at any eco alpha "
            "(recycling_bin, trash_bin): what you want is out of reach of eco steering") in out
