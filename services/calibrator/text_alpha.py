"""Alpha from rated texts by search: the alpha at which the steered model best explains
what the user liked over what they disliked.

An imported pair says "for this query, this continuation rather than that one". For
each pair and each candidate alpha, llm_steer gives the steered model's probability of
the liked continuation against the disliked one (whole-continuation likelihoods, the
two renormalised), recorded as TextCurveComputed. The search maximises

    sum over pairs of log P_alpha(liked) - prior_weight * alpha^2

on the grid: a user whose likes are all on one side of the concept is explained best
at that end of the grid, a user whose likes are mixed in the middle. Its units are the
steering's own (the alpha that is then used), unlike the paper's projection formula,
whose bounded score lands between the decision's bands (docs/steering.md).
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

#: pairs per curve at most (a sample of a large import: alphas x pairs rows)
MAX_PAIRS = 48
_FLOOR = 1e-4


@dataclass
class TextAlphaResult:
    alpha: float
    pairs: int
    #: pairs whose liked continuation is the likelier one at ``alpha``
    explained: int
    loglik: float


def rating_pairs(ratings) -> list[tuple]:
    """(liked, disliked) ratings of the same query, imports only, in a stable order:
    each liked continuation with the first unused disliked one of its query."""
    by_query: dict[str, tuple[list, list]] = {}
    for r in sorted(ratings, key=lambda r: r.event_id):
        if r.origin != "import" or r.weight == 0:
            continue
        liked, disliked = by_query.setdefault(r.query, ([], []))
        (liked if r.weight > 0 else disliked).append(r)
    out = []
    for query in sorted(by_query):
        liked, disliked = by_query[query]
        out.extend(zip(liked, disliked))
    return out


def pairs_digest(pairs) -> str:
    text = "\n".join(f"{a.event_id}:{b.event_id}" for a, b in pairs)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def sample(pairs, n: int = MAX_PAIRS) -> list:
    """At most ``n`` pairs, evenly spread over the stable order (deterministic)."""
    if len(pairs) <= n:
        return list(pairs)
    step = len(pairs) / n
    return [pairs[int(i * step)] for i in range(n)]


def search_text_alpha(alphas: list[float], p_liked: list[list[float]],
                      prior_weight: float = 0.05) -> TextAlphaResult | None:
    if not alphas or not p_liked or not p_liked[0]:
        return None
    best_key, best = None, None
    for a, row in zip(alphas, p_liked):
        loglik = sum(math.log(min(max(p, _FLOOR), 1 - _FLOOR)) for p in row)
        key = loglik - prior_weight * a * a
        if best_key is None or key > best_key + 1e-12:
            best_key = key
            best = TextAlphaResult(alpha=a, pairs=len(row),
                                   explained=sum(p > 0.5 for p in row), loglik=loglik)
    return best
