"""The paper's alpha formula and the calibrator's state, without a model."""
import numpy as np
import pytest

from schemas.events import (AlphaUpdated, LayerProjection, ProjectionsComputed,
                            RatingSubmitted, SteeringVectorTrained, TaskRequested)
from services.calibrator.alpha import compute_alpha
from services.calibrator.state import CalibratorState


def test_formula_matches_a_hand_computed_layer():
    # two layers; liked mean (4, 1), disliked mean (0, 3)
    x = np.array([[3.0, 1.0], [5.0, 1.0], [0.0, 2.0], [0.0, 4.0]])
    w = np.array([1, 1, -1, -1])
    res = compute_alpha(x, w, [7, 8], eps=0.0, min_separation=0.0)
    s7 = (4 - 0) / (4 + 0)
    s8 = (1 - 3) / (1 + 3)
    assert [l.layer for l in res.layers] == [7, 8]
    assert res.layers[0].score == pytest.approx(s7) and res.layers[1].score == pytest.approx(s8)
    assert res.layers[1].strength == pytest.approx(2 * s8)
    assert res.alpha == pytest.approx(2 * (s7 + s8) / 2)
    assert res.n_liked == 2 and res.n_disliked == 2


def test_sign_follows_what_the_user_liked():
    rng = np.random.default_rng(0)
    healthy = rng.normal(5, 1, (20, 4))
    junk = rng.normal(-5, 1, (20, 4))
    x = np.vstack([healthy, junk])
    likes_healthy = compute_alpha(x, np.r_[np.ones(20), -np.ones(20)], [0, 1, 2, 3])
    likes_junk = compute_alpha(x, np.r_[-np.ones(20), np.ones(20)], [0, 1, 2, 3])
    assert likes_healthy.alpha > 1.5 and likes_junk.alpha < -1.5
    assert likes_healthy.relevant and likes_junk.relevant
    assert -2 <= likes_junk.alpha <= 2


def test_a_concept_that_does_not_separate_is_irrelevant():
    rng = np.random.default_rng(1)
    x = rng.normal(3, 1, (40, 4))  # likes and dislikes from the same distribution
    w = np.r_[np.ones(20), -np.ones(20)]
    res = compute_alpha(x, w, [0, 1, 2, 3], min_separation=0.8)
    assert not res.relevant and res.alpha == 0.0
    assert abs(res.separation) < 0.8


def test_only_likes_steers_nothing():
    res = compute_alpha(np.ones((3, 2)), np.ones(3), [0, 1])
    assert res.alpha == 0 and not res.relevant and res.n_disliked == 0


def test_star_weights_count_by_distance_from_neutral():
    # stars 5 (w=+1) at 10, stars 4 (w=+0.5) at 4, stars 3 (w=0) at 100, stars 1 (w=-1) at -2
    x = np.array([[10.0], [4.0], [100.0], [-2.0]])
    res = compute_alpha(x, np.array([1.0, 0.5, 0.0, -1.0]), [0], eps=0.0, min_separation=0,
                        min_each=1)
    p = (10 * 1 + 4 * 0.5) / 1.5  # the neutral 100 is ignored
    assert res.layers[0].pos == pytest.approx(p)
    assert res.layers[0].neg == pytest.approx(-2.0)
    assert res.alpha == pytest.approx(2 * (p + 2) / (p + 2))
    assert res.n_liked == 2 and res.n_disliked == 1


def _vec(concept="healthiness", vid="v1", layers=4):
    return SteeringVectorTrained(source="t", concept=concept, vector_id=vid, path="p",
                                 method="pca", model_id="m", num_layers=layers, hidden_size=8,
                                 token_position="last", dataset_hash="h", n_pairs=10)


def _proj(rating, values, vid="v1"):
    return ProjectionsComputed(source="t", user_id=rating.user_id, rating_event_id=rating.event_id,
                               concept="healthiness", vector_id=vid,
                               layer_ids=list(range(len(values))), first=list(values))


def history():
    evs = [_vec()]
    for i in range(6):
        r = RatingSubmitted(source="t", user_id="ann", score=1 if i % 2 else -1, origin="import",
                            query=f"q{i}", continuation=f"c{i}")
        evs += [r, _proj(r, [3.0 + i if i % 2 else -2.0 - i] * 4)]
    return evs


def test_replay_is_deterministic_and_duplicates_change_nothing():
    a, b = CalibratorState(layer_override=[1, 2]), CalibratorState(layer_override=[1, 2])
    evs = history()
    for e in evs:
        a.apply(e)
    for e in evs + evs[3:7]:  # some events delivered twice
        b.apply(e)
    ra, rb = a.alpha("ann", "healthiness"), b.alpha("ann", "healthiness")
    assert ra.alpha == rb.alpha and ra.alpha > 0
    assert ra.n_ratings == rb.n_ratings == 6


def test_a_new_vector_invalidates_old_projections():
    s = CalibratorState()
    for e in history():
        s.apply(e)
    assert s.alpha("ann", "healthiness").n_ratings == 6
    s.apply(_vec(vid="v2"))
    assert s.alpha("ann", "healthiness").n_ratings == 0
    assert len(s.missing_projections("healthiness")) == 6


def test_episode_ratings_must_name_a_known_episode_of_that_user():
    s = CalibratorState()
    task = TaskRequested(source="t", user_id="ann", instruction="grab me a snack")
    s.apply(task)
    ok = RatingSubmitted(source="t", user_id="ann", episode_id=task.episode_id, score=1)
    unknown = RatingSubmitted(source="t", user_id="ann", episode_id="ep-nope", score=1)
    wrong = RatingSubmitted(source="t", user_id="bob", episode_id=task.episode_id, score=1)
    assert s.check_rating(ok) is None
    assert s.check_rating(unknown).code == "unknown_episode"
    assert s.check_rating(wrong).code == "wrong_user"


def test_re_rating_an_episode_replaces_the_earlier_rating():
    s = CalibratorState()
    s.apply(_vec())
    task = TaskRequested(source="t", user_id="ann", instruction="grab me a snack")
    s.apply(task)
    first = RatingSubmitted(source="t", user_id="ann", episode_id=task.episode_id, score=1)
    second = RatingSubmitted(source="t", user_id="ann", episode_id=task.episode_id, score=-1)
    s.apply(first)
    s.apply(second)
    assert [r.event_id for r in s.active_ratings("ann")] == [second.event_id]


def test_alpha_updated_is_remembered_as_published():
    s = CalibratorState()
    ev = AlphaUpdated(source="t", user_id="ann", concept="healthiness", alpha=0.5, n_ratings=2)
    s.apply(ev)
    assert s.published[("ann", "healthiness")] is ev
