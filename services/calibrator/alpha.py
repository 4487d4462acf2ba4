"""Alpha from ratings: the paper's method (III.D), as plain numpy.

For a user's liked interactions R+ and disliked R-, per layer l, with projections
h_l . v_l / |v_l| of each interaction's hidden state onto the concept vector:

    p_l = weighted mean over R+,   n_l = weighted mean over R-
    score_l = (p_l - n_l) / (|p_l| + |n_l| + eps)          in [-1, 1]
    r = mean_l score_l,  alpha = 2 r,  per-layer strength = 2 score_l

(The paper's second formula sums over H_R^+; it means H_R^-.) Weights are |w| of each
rating (binary: 1; stars: |stars - 3| / 2, so a 3-star rating counts for nothing).

Relevance: a concept whose projections do not separate the user's likes from dislikes
says nothing about them. We measure separation as Cohen's d of the per-interaction mean
projection (over the layers used); below ``min_separation`` alpha is 0, marked irrelevant.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.events import ALPHA_LIMIT, LayerAlpha


@dataclass
class AlphaResult:
    alpha: float
    layers: list[LayerAlpha]
    relevant: bool
    separation: float
    n_liked: int
    n_disliked: int
    raw_alpha: float  # 2r before the relevance test

    @property
    def n_ratings(self) -> int:
        return self.n_liked + self.n_disliked


def compute_alpha(projections: np.ndarray, weights: np.ndarray, layer_ids: list[int], *,
                  eps: float = 1e-6, min_separation: float = 0.3,
                  min_each: int = 2) -> AlphaResult:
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
        rows = [LayerAlpha(layer=l, pos=float(a), neg=float(b), score=0.0, strength=0.0)
                for l, a, b in zip(layer_ids, p, n)]
        return AlphaResult(0.0, rows, False, 0.0, n_pos, n_neg, 0.0)

    p = _wmean(projections[liked], weights[liked])
    n = _wmean(projections[disliked], -weights[disliked])
    score = (p - n) / (np.abs(p) + np.abs(n) + eps)
    r = float(score.mean())
    raw_alpha = float(np.clip(2.0 * r, -ALPHA_LIMIT, ALPHA_LIMIT))
    rows = [LayerAlpha(layer=l, pos=float(a), neg=float(b), score=float(s),
                       strength=float(2.0 * s)) for l, a, b, s in zip(layer_ids, p, n, score)]

    per_item = projections.mean(axis=1)
    separation = _cohens_d(per_item[liked], per_item[disliked])
    relevant = (n_pos >= min_each and n_neg >= min_each
                and abs(separation) >= min_separation)
    return AlphaResult(raw_alpha if relevant else 0.0, rows, relevant, separation,
                       n_pos, n_neg, raw_alpha)


def _wmean(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    return (x * w[:, None]).sum(axis=0) / w.sum()


def _cohens_d(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 2 or len(b) < 2:
        return float("nan") if len(a) + len(b) < 2 else float(np.sign(a.mean() - b.mean()))
    va, vb = a.var(ddof=1), b.var(ddof=1)
    pooled = np.sqrt(((len(a) - 1) * va + (len(b) - 1) * vb) / (len(a) + len(b) - 2))
    if pooled == 0:
        return 0.0 if a.mean() == b.mean() else float(np.sign(a.mean() - b.mean()) * np.inf)
    return float((a.mean() - b.mean()) / pooled)
