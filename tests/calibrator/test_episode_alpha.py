"""The episode search (services/calibrator/episode_alpha.py) on synthetic decision curves.

A synthetic scene whose decision moves chocolate -> pasta -> granola -> apple as alpha
rises, like the default model's (docs/steering.md, "The decision"): the search must land
in the favourite's band from likes and dislikes alone, and stay a pure function.
"""
from __future__ import annotations

import math

from services.calibrator.episode_alpha import DEFAULT_GRID, RatedEpisode, search_alpha

OBJECTS = ["chocolate", "pasta", "granola", "apple"]
#: alpha bands where each object is the decision's pick (on DEFAULT_GRID's 0.25 steps;
#: no grid point is halfway between two centres, so no pick is a tie)
BANDS = {"chocolate": (-2.0, -1.0), "pasta": (-0.75, 0.0), "granola": (0.25, 1.0),
         "apple": (1.25, 2.0)}
CENTRE = {o: (lo + hi) / 2 for o, (lo, hi) in BANDS.items()}


def curve(shift: float = 0.0):
    """Per grid alpha, a softmax whose argmax follows BANDS (shifted by ``shift``)."""
    out = []
    for a in DEFAULT_GRID:
        scores = {o: -abs(a - shift - CENTRE[o]) * 3 for o in OBJECTS}
        top = max(scores.values())
        w = {o: math.exp(s - top) for o, s in scores.items()}
        z = sum(w.values())
        out.append({o: v / z for o, v in w.items()})
    return tuple(out)


def pick(alpha: float, shift: float = 0.0) -> str:
    probs = curve(shift)[DEFAULT_GRID.index(alpha)]
    return max(probs, key=probs.get)


def episode(i: int, chosen: str, liked: bool, shift: float = 0.0) -> RatedEpisode:
    return RatedEpisode(f"e{i}", chosen, 1.0 if liked else -1.0, DEFAULT_GRID, curve(shift))


def simulate(favourite: str, start: float = 0.0, shifts=(0.0, 0.1, -0.1, 0.2, -0.2)):
    """A new user who likes only the favourite: ask, rate, re-learn, five times."""
    alpha, rated = start, []
    for i, shift in enumerate(shifts):
        got = pick(alpha, shift)
        rated.append(episode(i, got, got == favourite, shift))
        alpha = search_alpha(rated).alpha
    return alpha, rated


def test_no_rated_episodes_gives_none():
    assert search_alpha([]) is None
    assert search_alpha([RatedEpisode("e", "apple", 0.0, DEFAULT_GRID, curve())]) is None


def test_a_like_lands_in_the_middle_of_the_liked_objects_band():
    for favourite, (lo, hi) in BANDS.items():
        res = search_alpha([episode(0, favourite, True)])
        assert lo <= res.alpha <= hi, (favourite, res.alpha)
        assert res.explained == 1 and res.n_liked == 1


def test_an_in_between_objects_like_lands_inside_its_band_not_on_an_edge():
    # an edge fails on a request whose band sits a little off: the grid has points
    # inside a band of 0.75, and the likelihood prefers them
    for favourite in ("pasta", "granola"):
        lo, hi = BANDS[favourite]
        res = search_alpha([episode(0, favourite, True), episode(1, favourite, True, 0.1)])
        assert lo < res.alpha < hi, (favourite, res.alpha)


def test_a_dislike_moves_alpha_out_of_the_disliked_band():
    res = search_alpha([episode(0, "pasta", False)])
    assert pick(res.alpha) != "pasta"
    assert res.explained == 1 and res.n_disliked == 1


def test_five_rated_episodes_find_each_favourite():
    for favourite in OBJECTS:
        alpha, rated = simulate(favourite)
        assert pick(alpha) == favourite, (favourite, alpha, [(e.chosen, e.weight) for e in rated])


def test_the_prior_decides_only_between_equally_good_alphas():
    # one dislike of pasta: both sides explain it; the prior picks the side
    rated = [episode(0, "pasta", False)]
    assert search_alpha(rated, prior=1.5, prior_weight=1.0).alpha > 0
    assert search_alpha(rated, prior=-1.5, prior_weight=1.0).alpha < 0
    # a like of chocolate outweighs any prior towards apple
    assert pick(search_alpha([episode(0, "chocolate", True)], prior=2.0,
                             prior_weight=0.05).alpha) == "chocolate"


def test_contradicting_ratings_keep_the_majority():
    rated = [episode(0, "apple", True), episode(1, "apple", True), episode(2, "apple", False)]
    res = search_alpha(rated)
    assert pick(res.alpha) == "apple" and res.explained == 2 and res.rated == 3


def test_the_search_is_a_pure_function():
    _, rated = simulate("granola")
    assert search_alpha(rated).alpha == search_alpha(list(rated)).alpha


def test_a_liked_object_no_alpha_picks_is_named_out_of_reach():
    # a compost bin for a bottle: the user got it once (the decision's prior) and liked
    # it, but on this curve (as on the eco scene's) no alpha makes it the pick
    never = {"granola": 0.05}
    off_scale = RatedEpisode("e9", "granola", 1.0, DEFAULT_GRID,
                             tuple({**p, **never} for p in curve(5.0)))
    res = search_alpha([off_scale, episode(1, "apple", True)])
    assert res.out_of_reach == ("granola",)
    assert pick(res.alpha) == "apple" and res.explained == 1    # the other like decides
    # reachable likes and dislikes are never named
    _, rated = simulate("granola")
    assert search_alpha(rated).out_of_reach == ()
    assert search_alpha([episode(0, "pasta", False)]).out_of_reach == ()


def test_a_user_who_disliked_every_object_any_alpha_picks_is_told_so():
    # a scene whose decision picks only chocolate or apple, whatever the alpha: a
    # granola-lover dislikes both and is never offered what they want
    two = tuple({"chocolate": 0.5 + 0.2 * (p["chocolate"] - p["apple"]),
                 "granola": 0.0, "apple": 0.5 - 0.2 * (p["chocolate"] - p["apple"])}
                for p in curve())
    def got(i, chosen):
        return RatedEpisode(f"e{i}", chosen, -1.0, DEFAULT_GRID, two)
    res = search_alpha([got(0, "chocolate"), got(1, "apple"), got(2, "apple")])
    assert res.all_disliked == ("apple", "chocolate") and res.n_liked == 0
    # one object left that some alpha picks and that was not disliked: not yet
    assert search_alpha([got(0, "chocolate"), got(1, "chocolate")]).all_disliked == ()
    # on the four-band curve, dislikes of three objects leave the fourth to find
    rated = [episode(i, o, False) for i, o in enumerate(["pasta", "granola", "apple"])]
    assert search_alpha(rated).all_disliked == ()
    # a like: the user was given something they wanted
    assert search_alpha([got(0, "chocolate"), got(1, "apple"),
                         RatedEpisode("e3", "apple", 1.0, DEFAULT_GRID, two)]).all_disliked == ()
