"""The text search's arithmetic (services/calibrator/text_alpha.py); the real model's
behaviour is in docs/steering.md ("Learning alpha from rated texts")."""
from services.calibrator.state import Rating
from services.calibrator.text_alpha import pairs_digest, rating_pairs, sample, search_text_alpha

GRID = [-2.0, -1.0, 0.0, 1.0, 2.0]


def rating(eid, query, weight, origin="import"):
    return Rating(eid, "u", None, weight, query, f"cont {eid}", origin)


def test_pairs_join_a_like_and_a_dislike_of_one_query_imports_only():
    ratings = [rating("a1", "q1", 1), rating("a2", "q1", -1), rating("b1", "q2", 1),
               rating("c1", "q3", -1), rating("e1", "q4", 1, origin="episode"),
               rating("e2", "q4", -1, origin="episode"), rating("n1", "q5", 0)]
    pairs = rating_pairs(ratings)
    assert [(a.event_id, b.event_id) for a, b in pairs] == [("a1", "a2")]
    assert pairs_digest(pairs) == pairs_digest(rating_pairs(list(reversed(ratings))))


def test_sample_is_spread_and_deterministic():
    items = list(range(100))
    assert sample(items, 10) == [0, 10, 20, 30, 40, 50, 60, 70, 80, 90] == sample(items, 10)
    assert sample(items[:5], 10) == items[:5]


def test_one_sided_likes_go_to_that_end_mixed_likes_to_the_middle():
    # P(liked) per alpha: rises with alpha for a pair whose liked text is "healthy"
    rising = [0.1, 0.3, 0.5, 0.7, 0.9]
    falling = list(reversed(rising))
    healthy = search_text_alpha(GRID, [[p] * 6 for p in rising])
    assert healthy.alpha == 2.0 and healthy.explained == 6 and healthy.pairs == 6
    junk = search_text_alpha(GRID, [[p] * 6 for p in falling])
    assert junk.alpha == -2.0
    mixed = search_text_alpha(GRID, [[r] * 3 + [f] * 3 for r, f in zip(rising, falling)])
    assert mixed.alpha == 0.0
    assert search_text_alpha(GRID, []) is None
