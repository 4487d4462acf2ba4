"""The paper's alpha formula and the calibrator's state, without a model."""
import warnings

import numpy as np
import pytest

from schemas.events import (
    AlphaUpdated,
    ProjectionsComputed,
    RatingSubmitted,
    SteeringVectorTrained,
    TaskRequested,
)
from services.calibrator.alpha import D_CAP, compute_alpha
from services.calibrator.state import CalibratorState


def test_formula_matches_a_hand_computed_layer():
    # two layers; liked mean (4, 1), disliked mean (0, 3)
    x = np.array([[3.0, 1.0], [5.0, 1.0], [0.0, 2.0], [0.0, 4.0]])
    w = np.array([1, 1, -1, -1])
    res = compute_alpha(x, w, [7, 8], eps=0.0, min_separation=0.0)
    s7 = (4 - 0) / (4 + 0)
    s8 = (1 - 3) / (1 + 3)
    assert [layer.layer for layer in res.layers] == [7, 8]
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


def _cohens_d(a, b):
    pooled = np.sqrt(((len(a) - 1) * a.var(ddof=1) + (len(b) - 1) * b.var(ddof=1))
                     / (len(a) + len(b) - 2))
    return (a.mean() - b.mean()) / pooled


def _group(rng, n, means, sds):
    """n rows whose per-column means are exactly ``means`` and spreads about ``sds``."""
    noise = rng.normal(0, 1, (n, len(means)))
    noise = (noise - noise.mean(axis=0)) / noise.std(axis=0, ddof=1)
    return np.asarray(means) + noise * np.asarray(sds)


def _scales_case(rng, big_diff, big_sd=2.5):
    """Layers 0-4: values near -1, spread 0.25, liked 0.5 above disliked. Layers 5-9:
    10x larger and of opposite sign (near +10, spread ``big_sd``), liked ``big_diff``
    above disliked."""
    small_liked, small_disliked = [-0.75] * 5, [-1.25] * 5
    big_liked, big_disliked = [10 + big_diff / 2] * 5, [10 - big_diff / 2] * 5
    sds = [0.25] * 5 + [big_sd] * 5
    liked = _group(rng, 30, small_liked + big_liked, sds)
    disliked = _group(rng, 30, small_disliked + big_disliked, sds)
    return np.vstack([liked, disliked]), np.r_[np.ones(30), -np.ones(30)]


@pytest.mark.parametrize("big_diff, big_sd", [(-0.5, 2.5), (0.0, 6.0)],
                         ids=["big-layers-the-other-way", "big-layers-noise-only"])
def test_layers_of_different_scales_do_not_drown_a_real_separation(big_diff, big_sd):
    rng = np.random.default_rng(7)
    x, w = _scales_case(rng, big_diff, big_sd)
    liked, disliked = x[w > 0], x[w < 0]
    # the failure: the per-interaction mean over layers separates nothing
    assert abs(_cohens_d(liked.mean(axis=1), disliked.mean(axis=1))) < 0.3
    # ... though every small layer separates clearly, on its own scale
    assert all(_cohens_d(liked[:, layer], disliked[:, layer]) > 1.5 for layer in range(5))

    layers = list(range(12, 22))
    res = compute_alpha(x, w, layers)
    assert res.relevant and res.reason == ""
    assert res.separation >= 0.3
    assert res.alpha > 0 and res.alpha == res.raw_alpha
    # the user who liked the other side: same relevance, alpha the other way
    flipped = compute_alpha(x, -w, layers)
    assert flipped.relevant and flipped.alpha < 0
    assert flipped.separation == pytest.approx(-res.separation)
    # the per-layer rows are still the paper's formula
    p, n = liked.mean(axis=0), disliked.mean(axis=0)
    assert [r.score for r in res.layers] == pytest.approx(list((p - n) / (abs(p) + abs(n) + 1e-6)))


def test_the_relevance_test_does_not_depend_on_a_layers_scale_or_sign():
    rng = np.random.default_rng(3)
    x, w = _scales_case(rng, -0.5)
    layers = list(range(10))
    res = compute_alpha(x, w, layers)
    # rescaling and shifting a layer changes nothing
    factor = np.array([1, 100, 0.01, 3, 1, 7, 1, 0.5, 1, 20])
    shifted = compute_alpha(x * factor + 50, w, layers)
    assert shifted.separation == pytest.approx(res.separation)
    # flipping a layer's sign flips only that layer's share (1 / #layers of its d)
    flip = np.ones(10)
    flip[[1, 6]] = -1
    d1, d6 = (_cohens_d(x[w > 0, layer], x[w < 0, layer]) for layer in (1, 6))
    flipped = compute_alpha(x * flip, w, layers)
    assert flipped.separation == pytest.approx(res.separation - 2 * (d1 + d6) / 10)


@pytest.mark.parametrize("seed", range(20))
def test_pure_noise_is_irrelevant_and_says_so(seed):
    rng = np.random.default_rng(seed)
    # 12 layers of different scales and signs; likes and dislikes alike
    offset = rng.normal(0, 20, 12)
    scale = rng.uniform(0.5, 10, 12)
    x = offset + scale * rng.normal(0, 1, (60, 12))
    w = np.r_[np.ones(30), -np.ones(30)]
    res = compute_alpha(x, w, list(range(12, 24)))
    assert not res.relevant and res.alpha == 0.0
    assert abs(res.separation) < 0.3
    need = "0.30" if res.separation >= 0 else "-0.30"
    assert res.reason == f"no separation: d = {res.separation:.2f} (need {need})"
    assert res.raw_alpha != 0.0  # the formula was computed, only not used


def test_the_no_separation_reason_never_rounds_up_to_the_threshold():
    x = np.array([[0.0], [1.0], [0.0], [1.0]])
    res = compute_alpha(x, np.array([1, 1, -1, -1]), [0])
    assert not res.relevant and res.reason == "no separation: d = 0.00 (need 0.30)"
    # liked m +- 1, disliked 0 +- 1: pooled sd sqrt(2), d = m / sqrt(2) = 0.2997, which
    # "0.30" would misreport as meeting "need 0.30"
    m = 0.2997 * np.sqrt(2)
    x = np.array([[m - 1], [m + 1], [-1.0], [1.0]])
    res = compute_alpha(x, np.array([1, 1, -1, -1]), [0])
    assert res.separation == pytest.approx(0.2997) and not res.relevant
    assert res.reason == "no separation: d = 0.2997 (need 0.30)"
    res = compute_alpha(x, np.array([-1, -1, 1, 1]), [0])
    assert res.reason == "no separation: d = -0.2997 (need -0.30)"


def test_too_few_ratings_say_how_many_are_missing():
    # a clear separation, but 1 liked is not enough to trust it
    x = np.array([[5.0, 5.0], [0.0, 0.1], [0.1, 0.0], [0.05, 0.05]])
    res = compute_alpha(x, np.array([1, -1, -1, -1]), [0, 1])
    assert not res.relevant and res.alpha == 0.0 and res.raw_alpha > 0
    assert res.reason == "too few ratings: 1 liked, 3 disliked (need 2 of each)"
    res = compute_alpha(x, np.array([1, 1, -1, -1]), [0, 1], min_each=3)
    assert res.reason == "too few ratings: 2 liked, 2 disliked (need 3 of each)"
    # with enough of each the same kind of data is relevant, reason empty
    x6 = np.array([[5.0, 5.0], [5.2, 4.9], [0.0, 0.1], [0.1, 0.0], [0.05, 0.05]])
    ok = compute_alpha(x6, np.array([1, 1, -1, -1, -1]), [0, 1])
    assert ok.relevant and ok.reason == "" and ok.alpha > 0


def test_only_likes_or_only_dislikes_say_what_is_missing():
    res = compute_alpha(np.arange(10.0).reshape(5, 2), np.ones(5), [0, 1])
    assert res.reason == "only liked ratings (5); need 2 disliked too"
    res = compute_alpha(np.arange(6.0).reshape(3, 2), -np.ones(3), [0, 1])
    assert not res.relevant and res.alpha == 0
    assert res.reason == "only disliked ratings (3); need 2 liked too"
    res = compute_alpha(np.ones((2, 2)), np.zeros(2), [0, 1])  # neutral ratings only
    assert not res.relevant and res.reason == "no liked or disliked ratings (need 2 of each)"
    res = compute_alpha(np.zeros((0, 2)), np.zeros(0), [0, 1])
    assert res.reason == "no liked or disliked ratings (need 2 of each)"
    assert all(np.isfinite([r.pos, r.neg, r.score]).all() for r in res.layers)


def _finite(res):
    values = [res.alpha, res.raw_alpha, res.separation]
    values += [v for r in res.layers for v in (r.pos, r.neg, r.score, r.strength)]
    return bool(np.isfinite(values).all())


def test_zero_variance_layers_give_no_nan():
    rng = np.random.default_rng(5)
    w = np.r_[np.ones(10), -np.ones(10)]
    signal = np.r_[rng.normal(1, 1, 10), rng.normal(-1, 1, 10)]
    x = np.column_stack([signal, np.zeros(20), np.full(20, 0.1), np.full(20, 1e6 / 3)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "invalid value" or "divide by zero" either
        res = compute_alpha(x, w, [0, 1, 2, 3])
        alone = compute_alpha(x[:, :1], w, [0])
        constant = compute_alpha(x[:, 1:], w, [1, 2, 3])
        # a layer with no spread within liked and within disliked: a perfect split
        split = compute_alpha(np.column_stack([np.r_[np.ones(10), np.zeros(10)], x[:, 1]]),
                              w, [0, 1])
    assert _finite(res) and _finite(alone) and _finite(constant) and _finite(split)
    # constant layers say nothing: they neither add to nor dilute the separation
    assert res.separation == pytest.approx(alone.separation) and res.relevant
    assert constant.separation == 0.0 and not constant.relevant
    assert constant.reason == "no separation: d = 0.00 (need 0.30)"
    assert split.relevant and split.separation == pytest.approx(D_CAP) and split.alpha > 0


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


def test_ratings_that_name_the_concept_are_relevant_without_the_separation_test():
    # a middling user: liked the further-along side two times in three, so likes and
    # dislikes overlap and d is small; the level still says where they stand
    rng = np.random.default_rng(5)
    along = rng.normal(0, 1, 30) + 2.0        # the compliant side of each pair
    against = rng.normal(0, 1, 30)
    liked = np.where(np.arange(30) % 3 != 2, along, against)
    disliked = np.where(np.arange(30) % 3 != 2, against, along)
    x = np.r_[liked, disliked][:, None] * np.ones(3)
    w = np.r_[np.ones(30), -np.ones(30)]
    plain = compute_alpha(x, w, [0, 1, 2], min_separation=0.8)
    assert not plain.relevant and plain.reason.startswith("no separation")
    named = compute_alpha(x, w, [0, 1, 2], min_separation=0.8, declared=True)
    assert named.relevant and named.reason == ""
    assert named.separation == plain.separation < 0.8
    assert named.alpha == named.raw_alpha == plain.raw_alpha
    assert 0.5 < named.level == plain.level < 0.8
    # naming the concept does not make up for too few ratings
    few = compute_alpha(x[[0, 30]], w[[0, 30]], [0, 1, 2], declared=True)
    assert not few.relevant and "liked" in few.reason
