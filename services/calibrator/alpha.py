"""Alpha from ratings: the paper's method (III.D), as plain numpy.

For a user's liked interactions R+ and disliked R-, per layer l, with projections
h_l . v_l / |v_l| of each interaction's hidden state onto the concept vector:

    p_l = weighted mean over R+,   n_l = weighted mean over R-
    score_l = (p_l - n_l) / (|p_l| + |n_l| + eps)          in [-1, 1]
    r = mean_l score_l,  alpha = 2 r,  per-layer strength = 2 score_l

(The paper's second formula sums over H_R^+; it means H_R^-.) Weights are |w| of each
rating (binary: 1; stars: |stars - 3| / 2, so a 3-star rating counts for nothing).

Relevance: a concept whose projections do not separate the user's likes from dislikes
says nothing about them; its alpha is 0, it is marked irrelevant and ``reason`` says why.

The test is per layer, then combined: ``separation`` is the mean over the layers used of
each layer's Cohen's d (liked minus disliked, over the pooled within-group standard
deviation of that layer; every liked or disliked interaction counts once, whatever its
weight), and the concept is relevant when there are at least ``min_each`` liked and
``min_each`` disliked ratings and |separation| >= ``min_separation``, or when every rating
names the concept (``declared``: an imported pair's ``concept``). The separation guards
against ratings about something else moving a concept (food ratings and safety); ratings
the user said are about this concept need no such guard, and a user in the middle of it
(the safer side two times in three) separates weakly by the nature of their taste: their
level (``concept_level``, about 0.5-0.6) says where they stand, not that they don't care.

Why per layer and not the per-interaction mean projection over layers (what this did
first): projections differ in scale and even in sign from layer to layer (on the default
model layers 19-23 are 5-10x larger than layers 12-16, of opposite sign), so the raw
mean over layers is the big layers' noise, and a separation the other layers show clearly
vanished (liked 24.59 vs disliked 24.57). Cohen's d is scale-free, so each layer weighs
the same, as each layer's score weighs the same in r. Of the two scale-free ways (z-score
each layer, average the z's per interaction, take one d of that; or average the layers'
d), the mean of the layers' d was chosen because

* it stays an effect size on the scale ``min_separation`` is set on, whatever the number
  of layers and however correlated they are: one d of the averaged z's grows as
  independent noise averages out (up to sqrt(#layers) x the typical layer's d), so the
  same threshold would let 12 layers of weak effects, or of chance, pass where no layer
  comes near it;
* under pure noise it is at most as spread out as a single layer's d (the mean of
  correlated d's), so chance separations, e.g. food ratings making "safety" relevant,
  pass no more often than with one layer and less often the less the layers agree;
* if every layer separates by at least ``min_separation`` the same way, so does the mean.

Layers whose liked-minus-disliked differences have opposite signs cancel, as their scores
do in r. Degenerate layers: a layer whose projections are constant over the user's rated
interactions (pooled standard deviation 0, up to rounding) carries no information and is
left out of the mean (all constant: separation 0); a layer separating perfectly (no
spread within liked and within disliked, different means) counts as +-``D_CAP``, and every
layer's d is clipped to +-``D_CAP``, so one such layer cannot outweigh all the others
and nothing is NaN or infinite.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.events import ALPHA_LIMIT, LayerAlpha

#: Largest |Cohen's d| a single layer counts for (a perfect split counts this much).
D_CAP = 10.0
#: A standard deviation at most this fraction of the values' size is rounding: 0.
_REL_TOL = 1e-10


@dataclass
class AlphaResult:
    alpha: float
    layers: list[LayerAlpha]
    relevant: bool
    separation: float
    n_liked: int
    n_disliked: int
    raw_alpha: float  # 2r before the relevance test
    #: why the concept is irrelevant (alpha 0), for a person; "" when relevant
    reason: str = ""
    #: the user's level on the concept (concept_level); None without likes and dislikes
    level: float | None = None

    @property
    def n_ratings(self) -> int:
        return self.n_liked + self.n_disliked


def compute_alpha(projections: np.ndarray, weights: np.ndarray, layer_ids: list[int], *,
                  eps: float = 1e-6, min_separation: float = 0.3,
                  min_each: int = 2, declared: bool = False) -> AlphaResult:
    """``projections``: [n_ratings, n_layers] (columns are ``layer_ids``);
    ``weights``: [n_ratings], > 0 liked, < 0 disliked, 0 ignored."""
    projections = np.asarray(projections, dtype=np.float64)
    if projections.ndim != 2:
        projections = projections.reshape(len(weights), len(layer_ids))
    weights = np.asarray(weights, dtype=np.float64)
    liked, disliked = weights > 0, weights < 0
    n_pos, n_neg = int(liked.sum()), int(disliked.sum())
    if n_pos == 0 or n_neg == 0:
        # nothing to compare: report what there is, steer nothing
        p = _wmean(projections[liked], weights[liked]) if n_pos else np.zeros(len(layer_ids))
        n = _wmean(projections[disliked], -weights[disliked]) if n_neg else np.zeros(len(layer_ids))
        rows = [LayerAlpha(layer=layer, pos=float(a), neg=float(b), score=0.0, strength=0.0)
                for layer, a, b in zip(layer_ids, p, n)]
        return AlphaResult(0.0, rows, False, 0.0, n_pos, n_neg, 0.0,
                           reason=_too_few(n_pos, n_neg, min_each))

    p = _wmean(projections[liked], weights[liked])
    n = _wmean(projections[disliked], -weights[disliked])
    score = (p - n) / (np.abs(p) + np.abs(n) + eps)
    r = float(score.mean())
    raw_alpha = float(np.clip(2.0 * r, -ALPHA_LIMIT, ALPHA_LIMIT))
    rows = [LayerAlpha(layer=layer, pos=float(a), neg=float(b), score=float(s),
                       strength=float(2.0 * s)) for layer, a, b, s in zip(layer_ids, p, n, score)]

    separation = layer_separation(projections[liked], projections[disliked])
    reason = _too_few(n_pos, n_neg, min_each)
    if not reason and not declared and not abs(separation) >= min_separation:
        reason = f"no separation: d = {_fmt_d(separation, min_separation)} " \
                 f"(need {_num(min_separation if separation >= 0 else -min_separation)})"
    relevant = not reason
    return AlphaResult(raw_alpha if relevant else 0.0, rows, relevant, separation,
                       n_pos, n_neg, raw_alpha, reason=reason,
                       level=concept_level(projections, weights))


def concept_level(projections: np.ndarray, weights: np.ndarray) -> float | None:
    """How far along the concept the user's likes lie, against their dislikes: the
    (weighted) probability that a liked interaction projects further along the concept
    than a disliked one (ties count half), in [0, 1]. 1: every like is more <concept>
    than every dislike; 0.5: no preference; 0: the reverse.

    Each interaction's position is the mean over the layers of its z-scored projection
    (z over the user's rated interactions, per layer, so that each layer weighs the same,
    for the reason the relevance test is per layer). The level needs no pairing: it is
    the area under the ROC curve of that position as a liked/disliked classifier. None
    without at least one like and one dislike.
    """
    x = np.asarray(projections, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    liked, disliked = w > 0, w < 0
    if not liked.any() or not disliked.any() or x.ndim != 2 or x.shape[1] == 0:
        return None
    rated = liked | disliked
    spread = x[rated].std(axis=0)
    informative = spread > _REL_TOL * np.abs(x[rated]).max(axis=0)
    if not informative.any():
        return 0.5
    z = (x[:, informative] - x[rated][:, informative].mean(axis=0)) / spread[informative]
    position = z.mean(axis=1)
    pos, pos_w = position[liked], w[liked]
    neg, neg_w = position[disliked], -w[disliked]
    order = np.argsort(neg, kind="stable")
    neg, neg_w = neg[order], neg_w[order]
    cum = np.concatenate([[0.0], np.cumsum(neg_w)])
    below = cum[np.searchsorted(neg, pos, side="left")]        # disliked weight strictly below
    not_above = cum[np.searchsorted(neg, pos, side="right")]   # ... below or tied
    wins = (pos_w * (below + 0.5 * (not_above - below))).sum()
    return float(wins / (pos_w.sum() * neg_w.sum()))


def layer_separation(pos: np.ndarray, neg: np.ndarray) -> float:
    """Mean over layers (columns) of Cohen's d of ``pos`` [n+, layers] against ``neg``
    [n-, layers]; constant layers are left out, each d is clipped to +-D_CAP."""
    pos, neg = np.asarray(pos, dtype=np.float64), np.asarray(neg, dtype=np.float64)
    if len(pos) == 0 or len(neg) == 0 or pos.shape[1] == 0:
        return 0.0
    both = np.vstack([pos, neg])
    size = np.abs(both).max(axis=0)
    spread = both.std(axis=0)  # pooled over all of the user's rated interactions
    informative = spread > _REL_TOL * size
    if not informative.any():
        return 0.0
    pos, neg, spread = pos[:, informative], neg[:, informative], spread[informative]
    diff = pos.mean(axis=0) - neg.mean(axis=0)
    df = len(pos) + len(neg) - 2
    if df < 1:  # one of each: no spread within the groups to measure by
        return float(np.sign(diff).mean())
    within = np.sqrt((((pos - pos.mean(axis=0)) ** 2).sum(axis=0)
                      + ((neg - neg.mean(axis=0)) ** 2).sum(axis=0)) / df)
    perfect = within <= _REL_TOL * spread
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(perfect, np.sign(diff) * D_CAP, diff / np.where(perfect, 1.0, within))
    return float(np.clip(d, -D_CAP, D_CAP).mean())


def _too_few(n_pos: int, n_neg: int, min_each: int) -> str:
    need = max(1, min_each)
    if n_pos == 0 and n_neg == 0:
        return f"no liked or disliked ratings (need {need} of each)"
    if n_neg == 0:
        return f"only liked ratings ({n_pos}); need {need} disliked too"
    if n_pos == 0:
        return f"only disliked ratings ({n_neg}); need {need} liked too"
    if n_pos < min_each or n_neg < min_each:
        return f"too few ratings: {n_pos} liked, {n_neg} disliked (need {min_each} of each)"
    return ""


def _num(x: float) -> str:
    return f"{x:.2f}" if round(x, 2) == x else f"{x:g}"


def _fmt_d(d: float, threshold: float) -> str:
    """``d`` to 2 decimals, more if 2 would round it up to the threshold it missed."""
    for digits in range(2, 9):
        text = f"{d:.{digits}f}"
        if abs(float(text)) < threshold:
            return text
    return f"{d:.9g}"


def _wmean(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (x * w[:, None]).sum(axis=0) / w.sum()
