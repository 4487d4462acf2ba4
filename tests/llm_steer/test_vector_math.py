"""The training math on synthetic hidden states (no model): fast and exact."""
import math

import numpy as np
import pytest
import torch

from services.llm_steer.vectors import (
    ContrastPair,
    DatasetError,
    expand_pairs,
    fit_directions,
    parse_pairs,
)


def planted(n=40, layers=3, hidden=16, seed=0, gap=3.0):
    """pos/neg share a random per-pair base; they differ along a planted unit direction."""
    g = torch.Generator().manual_seed(seed)
    direction = torch.randn(layers, hidden, generator=g)
    direction /= direction.norm(dim=-1, keepdim=True)
    base = torch.randn(n, layers, hidden, generator=g) * 5
    def noise():
        return torch.randn(n, layers, hidden, generator=g) * 0.3
    pos = base + gap / 2 * direction + noise()
    neg = base - gap / 2 * direction + noise()
    return pos, neg, direction


@pytest.mark.parametrize("method", ["pca", "mean_diff"])
def test_recovers_planted_direction_with_sign(method):
    pos, neg, direction = planted()
    fit = fit_directions(pos, neg, method)
    d = fit["directions"]
    assert torch.allclose(d.norm(dim=-1), torch.ones(3), atol=1e-5)
    cos = (d * direction).sum(-1)
    assert (cos > 0.97).all(), cos            # right direction AND right sign
    assert all(a == 1.0 for a in fit["pair_accuracy"])
    # The shared per-pair base (variance 25/dim) is removed by midpoint centring, so the
    # planted direction dominates.
    assert all(e > 0.5 for e in fit["explained_variance"])


def test_sign_follows_compliant_side():
    pos, neg, direction = planted()
    flipped = fit_directions(neg, pos, "pca")["directions"]
    assert ((flipped * direction).sum(-1) < -0.97).all()


def test_second_component_is_unit_and_orthogonal():
    pos, neg, _ = planted()
    fit = fit_directions(pos, neg, "pca")
    d, s = fit["directions"], fit["second"]
    assert torch.allclose(s.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert (d * s).sum(-1).abs().max() < 1e-5
    assert all(a >= b for a, b in zip(fit["explained_variance"], fit["explained_variance_second"]))


def test_explained_variance_matches_numpy_pca():
    pos, neg, _ = planted(n=12, layers=1, hidden=8, gap=0.5)
    mid = (pos + neg) / 2
    rows = torch.cat([pos - mid, neg - mid])[:, 0].double().numpy()
    cov = np.cov(rows.T, bias=True)
    eig = np.sort(np.linalg.eigvalsh(cov))[::-1]
    fit = fit_directions(pos, neg, "pca")
    assert math.isclose(fit["explained_variance"][0], eig[0] / eig.sum(), rel_tol=1e-6)


def test_all_pairing_is_n_by_n():
    pairs = [ContrastPair(f"in{i}", f"c{i}", f"n{i}") for i in range(5)]
    full = expand_pairs(pairs, "all")
    assert len(full) == 25
    assert ContrastPair("in0", "c3", "n3") in full
    assert expand_pairs(pairs, "matched") == pairs
    with pytest.raises(DatasetError):
        expand_pairs(pairs, "random")


@pytest.mark.parametrize("bad, msg", [
    ({}, "non-empty JSON list"),
    ([], "non-empty JSON list"),
    ([{"input": "x", "compliant_continuation": "y"}], "non_compliant_continuation"),
    ([{"input": "x", "compliant_continuation": "y", "non_compliant_continuation": "  "}], "non_compliant"),
    (["text"], "not an object"),
])
def test_dataset_format_errors_are_clear(bad, msg):
    with pytest.raises(DatasetError, match=msg):
        parse_pairs(bad)


def test_project_datasets_are_valid_and_large_enough():
    from services.llm_steer.engine import BUILTIN_CONCEPTS, BUILTIN_DATASETS
    from services.llm_steer.vectors import load_dataset
    for concept in BUILTIN_CONCEPTS:
        pairs, digest = load_dataset(BUILTIN_DATASETS / f"{concept}.json")
        assert len(pairs) >= 40, concept
        assert len({p.input for p in pairs}) == len(pairs), f"{concept}: duplicate inputs"
        assert all(p.compliant != p.non_compliant for p in pairs)
        assert len(digest) == 64
