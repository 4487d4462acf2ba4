"""Alpha from rated episodes: the alpha whose decisions best explain what the user rated.

An episode rating says "this object, for this request, in this scene: liked (or
disliked)". For each rated episode the planner gives the decision's probability of every
object at each candidate alpha (its ``decision_curve``, recorded as
DecisionCurveComputed). The search is over that grid:

1. **explained** (first): the weighted count of rated episodes the alpha gets right: a
   liked object is the decision's pick there, a disliked one is not;
2. **likelihood** (ties): sum of w * log P(liked object) and |w| * log(1 - P(disliked
   object)), which prefers the middle of a band over its edge and, with only dislikes,
   the alpha that moves furthest away from them;
3. **prior** (what is left): a small pull towards ``prior`` (the paper's alpha from the
   user's rated texts, or 0), so the texts decide until episodes say otherwise.

This is a 1-D search over a fixed grid, cheap once the curves exist, and a pure
function of the events: a replay gives the same alpha.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

#: candidate alphas: [-2, 2] in steps of 0.25. A curve is one batched pass of these 17
#: alphas x the scene's rotations (their mirrors are in the grid). Steps of 0.5 left an
#: in-between object's band (granola on +0.5..+1) only its two edges, and an edge fails
#: on requests whose band sits a little lower or higher: the moderately healthy user of
#: the preference loop got granola 6 times in 10 on the 0.5 grid, 9 on this one, with the
#: same ratings (bench/probe_loop.py; docs/steering.md, "Learning alpha from rated
#: episodes").
DEFAULT_GRID = tuple(round(-2.0 + 0.25 * i, 2) for i in range(17))

#: probabilities are clipped here before the log, so one certain-looking pick can't
#: outweigh everything else
_FLOOR = 1e-4


@dataclass(frozen=True)
class RatedEpisode:
    episode_id: str
    chosen: str
    weight: float                       # > 0 liked, < 0 disliked
    alphas: tuple[float, ...]
    #: per alpha: {object: probability}
    probabilities: tuple[dict[str, float], ...]


@dataclass
class EpisodeAlphaResult:
    alpha: float
    explained: int                      # rated episodes whose rating the alpha matches
    rated: int
    n_liked: int
    n_disliked: int
    loglik: float
    #: liked objects that no alpha of the grid makes the pick of their episode: steering
    #: this concept cannot bring them (a compost bin for a bottle: off the eco scale)
    out_of_reach: tuple[str, ...] = ()
    #: with no likes: every object some alpha of the grid picks for the rated episodes,
    #: when the user disliked each of them (what they want is on no alpha of this concept)
    all_disliked: tuple[str, ...] = ()


def _picks(probs: dict[str, float], chosen: str) -> bool:
    best = max(probs.values())
    return probs.get(chosen, 0.0) >= best - 1e-12


def search_alpha(episodes: list[RatedEpisode], prior: float = 0.0,
                 prior_weight: float = 0.05) -> EpisodeAlphaResult | None:
    """The best alpha on the episodes' common grid; None without rated episodes."""
    rated = [e for e in episodes if e.weight != 0]
    if not rated:
        return None
    grid = sorted(set.intersection(*(set(e.alphas) for e in rated)))
    if not grid:
        return None
    unreachable = sorted({e.chosen for e in rated if e.weight > 0 and not any(
        _picks(e.probabilities[e.alphas.index(a)], e.chosen) for a in grid)})
    picked_somewhere = {max(p, key=p.__getitem__) for e in rated
                        for p in (e.probabilities[e.alphas.index(a)] for a in grid) if p}
    disliked = {e.chosen for e in rated if e.weight < 0}
    exhausted = (tuple(sorted(picked_somewhere))
                 if len(rated) >= 2 and not any(e.weight > 0 for e in rated)
                 and picked_somewhere and picked_somewhere <= disliked else ())
    best_key, best = None, None
    for a in grid:
        explained_w, explained_n, loglik = 0.0, 0, 0.0
        for e in rated:
            probs = e.probabilities[e.alphas.index(a)]
            p = min(max(probs.get(e.chosen, 0.0), _FLOOR), 1 - _FLOOR)
            picked = _picks(probs, e.chosen)
            if e.weight > 0:
                hit = picked
                loglik += e.weight * math.log(p)
            else:
                hit = not picked
                loglik += -e.weight * math.log(1 - p)
            if hit:
                explained_w += abs(e.weight)
                explained_n += 1
        key = (round(explained_w, 9), loglik - prior_weight * (a - prior) ** 2)
        if best_key is None or key > best_key:
            best_key = key
            best = EpisodeAlphaResult(alpha=a, explained=explained_n, rated=len(rated),
                                      n_liked=sum(e.weight > 0 for e in rated),
                                      n_disliked=sum(e.weight < 0 for e in rated),
                                      loglik=loglik, out_of_reach=tuple(unreachable),
                                      all_disliked=exhausted)
    return best
