"""The calibrator's state with rated episodes (no model, no bus): which ratings count for
which concept, the episode search from recorded curves, and replay determinism."""
from __future__ import annotations

from schemas.events import (
    DecisionCurveComputed,
    EpisodeClosed,
    RatingSubmitted,
    SteeringVectorTrained,
    TaskRequested,
)
from services.calibrator.episode_alpha import DEFAULT_GRID
from services.calibrator.state import CalibratorState

OBJECTS = ["pasta", "apple", "chocolate", "granola"]


def vector(concept: str) -> SteeringVectorTrained:
    return SteeringVectorTrained(source="llm_steer", concept=concept, vector_id=f"{concept}-v1",
                                 path="x", method="pca", model_id="m", num_layers=30,
                                 hidden_size=8, token_position="last", dataset_hash="h",
                                 n_pairs=2)


def curve_rows():
    """chocolate up to -0.5, pasta at -0.25 and 0, granola +0.25..+1, apple above."""
    rows = []
    for a in DEFAULT_GRID:
        best = ("chocolate" if a < -0.25 else "pasta" if a < 0.25 else
                "granola" if a < 1.25 else "apple")
        rows.append([0.7 if o == best else 0.1 for o in OBJECTS])
    return rows


def episode(n: int, user: str, chosen: str, *, attributes=("healthiness",), override=None):
    eid = f"ep-{n:04d}"
    return eid, [
        TaskRequested(source="cli", episode_id=eid, user_id=user, instruction="a snack",
                      alpha_override=override),
        EpisodeClosed(source="planner", episode_id=eid, user_id=user, instruction="a snack",
                      chosen_object=chosen, grasped_object=chosen, success=True,
                      objects=OBJECTS, attributes=list(attributes), scene="snacks")]


def curve(eid: str, user: str, concept="healthiness") -> DecisionCurveComputed:
    return DecisionCurveComputed(source="calibrator", episode_id=eid, user_id=user,
                                 concept=concept, vector_id=f"{concept}-v1", prompt_id="d@1",
                                 alphas=list(DEFAULT_GRID), objects=OBJECTS,
                                 probabilities=curve_rows())


def rate(eid: str, user: str, liked: bool) -> RatingSubmitted:
    return RatingSubmitted(source="cli", user_id=user, episode_id=eid,
                           score=1.0 if liked else -1.0, query="a snack",
                           continuation="The robot brought it.", origin="episode")


def build(events):
    state = CalibratorState()
    for e in events:
        state.apply(e)
    return state


def history(user="gina"):
    events = [vector("healthiness"), vector("safety")]
    for n, (chosen, liked) in enumerate([("pasta", False), ("apple", False),
                                         ("granola", True)]):
        eid, evs = episode(n, user, chosen)
        events += evs + [curve(eid, user), rate(eid, user, liked)]
    return events


def test_rated_episodes_give_the_alpha_of_the_liked_band():
    state = build(history())
    res = state.episode_alpha("gina", "healthiness", prior=0.0)
    assert res is not None and res.explained == 3 and res.rated == 3
    assert 0.25 <= res.alpha < 1.25          # granola's band


def test_a_snack_episode_says_nothing_about_safety():
    state = build(history())
    ratings = state.active_ratings("gina")
    assert all(state.about(r, "healthiness") for r in ratings)
    assert not any(state.about(r, "safety") for r in ratings)
    assert state.episode_alpha("gina", "safety", prior=0.0) is None


def test_an_episode_without_a_recorded_curve_waits():
    events = history()
    events = [e for e in events if not (isinstance(e, DecisionCurveComputed)
                                        and e.episode_id == "ep-0002")]
    state = build(events)
    assert [eid for eid, _ in state.missing_curves("healthiness")] == ["ep-0002"]
    res = state.episode_alpha("gina", "healthiness", prior=0.0)
    assert res.rated == 2                     # the liked one is not counted yet


def test_a_later_rating_of_an_episode_replaces_the_earlier_one():
    events = history()
    events.append(rate("ep-0002", "gina", liked=False))   # changed her mind about granola
    state = build(events)
    assert len(state.active_ratings("gina")) == 3
    res = state.episode_alpha("gina", "healthiness", prior=0.0)
    assert res.n_liked == 0 and res.n_disliked == 3


def test_overridden_episodes_are_known_and_replay_is_deterministic():
    eid, evs = episode(9, "sweep", "apple", override={"healthiness": 2.0})
    state = build(history() + evs)
    assert eid in state.overridden
    again = build(history() + evs)
    assert (state.episode_alpha("gina", "healthiness", 0.0).alpha
            == again.episode_alpha("gina", "healthiness", 0.0).alpha)
