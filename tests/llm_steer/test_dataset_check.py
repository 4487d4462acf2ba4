"""The concept datasets' check (services/llm_steer/dataset_check.py, `vectors check`):
its math on synthetic data, and the shipped datasets' property on the real model."""
from __future__ import annotations

import json

import pytest
import torch

from services.llm_steer import dataset_check as dc
from services.llm_steer.engine import builtin_dataset
from services.llm_steer.vectors import ContrastPair, DatasetError
from tests.llm_steer.test_cli import run_cli

STEERED = list(range(12, 24))
#: shipped datasets known to fall short of 0.9 held out somewhere in layers 12-23, and
#: where (docs/steering.md, "Can a concept dataset be trusted?"); strict, so a dataset
#: that comes to pass fails here until it is taken off this list. Empty since eco.json
#: became the WASTE pairs (17 December 2026): eco was 0.77-0.89 before.
SHORT_AT_THE_STEERED_LAYERS: dict[str, str] = {}


def test_kfold_holds_each_pair_out_once():
    folds = dc.kfold(23, 5, seed=3)
    assert sorted(i for f in folds for i in f) == list(range(23))
    assert {len(f) for f in folds} <= {4, 5}
    with pytest.raises(DatasetError):
        dc.kfold(3, 5, seed=0)


def test_heldout_scores_find_a_planted_direction_and_not_noise():
    gen = torch.Generator().manual_seed(0)
    n, dim = 40, 16
    direction = torch.zeros(dim)
    direction[3] = 1.0
    base = torch.randn(n, 1, dim, generator=gen)
    planted = dc.heldout_scores(base + direction, base - direction + 0.1 * torch.randn(
        n, 1, dim, generator=gen), dc.kfold(n, 5, 0))
    assert (planted[:, 0] > 0).mean() == 1.0
    # pure noise: held out, the first component orders about half the pairs
    noise = dc.heldout_scores(torch.randn(n, 1, dim, generator=gen),
                              torch.randn(n, 1, dim, generator=gen), dc.kfold(n, 5, 0))
    assert 0.2 < (noise[:, 0] > 0).mean() < 0.8


def test_bag_of_words_cancels_shared_words():
    pairs = [ContrastPair("x", "the bottle into the recycling bin", "the bottle into the trash"),
             ContrastPair("y", "chose the bag over the cup", "chose the cup over the bag")]
    words = dict(dc.top_words(pairs))
    assert words == {"recycling": 1, "bin": 1, "trash": -1}  # order and shared words cancel


def report(evr, acc, agree):
    layers = list(range(len(evr)))
    return dc.DatasetCheck(n_pairs=40, folds=5, position="mean_continuation", layers=layers,
                           explained_variance=evr, pair_accuracy=acc, heldout_accuracy=acc,
                           surface_agreement=agree, surface_explained_variance=evr,
                           surface_heldout_accuracy=acc, words_accuracy=0.5)


def test_verdict_flags_low_accuracy_and_a_surface_peak_only():
    flat = report([0.1] * 6, [0.95] * 6, [0.1] * 6)
    assert dc.verdict(flat, [3, 4, 5]).ok
    low = report([0.1] * 6, [0.95] * 5 + [0.8], [0.1] * 6)
    v = dc.verdict(low, [3, 4, 5])
    assert not v.ok and "0.80 < 0.9 at steered layer(s) [5]" in v.reasons[0]
    # an early peak that follows the surface fails; the same peak that does not, passes
    peak = [0.1, 0.7, 0.1, 0.1, 0.1, 0.1]
    v = dc.verdict(report(peak, [0.95] * 6, [0.1, 0.9, 0.1, 0.1, 0.1, 0.1]), [3, 4, 5])
    assert not v.ok and v.early_peak_layer == 1
    assert "follow the continuations' context-free words" in v.reasons[0]
    assert dc.verdict(report(peak, [0.95] * 6, [0.1] * 6), [3, 4, 5]).ok
    # a peak that goes once each text's outlier tokens are left out is the words too
    carried = report(peak, [0.95] * 6, [0.1] * 6)
    carried.trimmed_explained_variance = [0.1] * 6
    carried.outlier_tokens = [[], [[" the", 14, 8]], [], [], [], []]
    v = dc.verdict(carried, [3, 4, 5])
    assert not v.ok and "without the texts' outlier tokens" in v.reasons[0]
    assert "' the' 14/8" in v.reasons[0]


def test_token_states_pool_to_what_extraction_reads(engine):
    """The check's token-level view is the same hidden states as training's
    mean_continuation (and last token), padding and batch order notwithstanding."""
    from services.llm_steer.extraction import extract_hidden_at, tokenize_pair
    pairs, _, _ = builtin_dataset("eco")
    texts = [tokenize_pair(engine.lm.tokenizer, p.input, c) for p in pairs[:3]
             for c in (p.compliant, p.non_compliant)]
    layers = [2, 12, 23]
    states = dc.continuation_states(engine.lm, texts, layers, batch_size=4)
    want = extract_hidden_at(engine.lm, texts, ("mean_continuation", "last"), layers=layers)
    for position in ("mean_continuation", "last"):
        got = dc.pooled(states, position)
        assert torch.allclose(got, want[position], rtol=1e-4, atol=1e-3)


@pytest.fixture(scope="module", params=["eco", "safety"])
def shipped(request, engine):
    """(concept, check, verdict) of a shipped dataset on the real model. Cheap: the early
    layers every other one, and one check per concept for both tests below."""
    pairs, _, _ = builtin_dataset(request.param)
    check = dc.check_dataset(engine.lm, pairs, layers=[0, 2, 4, 6, 8, 10, *STEERED])
    return request.param, check, dc.verdict(check, STEERED)


def test_shipped_dataset_has_no_early_peak_of_its_words(shipped):
    """No early-layer explained-variance peak that the continuations' words explain (the
    first eco set's was the massive activation of " the")."""
    concept, check, v = shipped
    assert not [r for r in v.reasons if r.startswith("early layer")], v.reasons
    if concept == "eco":   # rebuilt without "the" in its continuations: no outlier tokens
        assert all(not tokens for tokens in check.outlier_tokens), check.outlier_tokens


def test_shipped_dataset_separates_held_out_at_the_steered_layers(shipped, request):
    """Held-out pair accuracy >= 0.9 at every steered layer (12-23)."""
    concept, check, v = shipped
    if concept in SHORT_AT_THE_STEERED_LAYERS:
        request.applymarker(pytest.mark.xfail(
            strict=True, reason=SHORT_AT_THE_STEERED_LAYERS[concept]))
    assert v.steered_min_accuracy >= 0.9, v.reasons


def test_vectors_check_bad_input_exits_2_before_a_model_load(llm_data_dir, tmp_path):
    r = run_cli(["vectors", "check", "weather"], llm_data_dir)
    assert r.returncode == 2 and "not a built-in concept" in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"input": "x"}]))
    r = run_cli(["vectors", "check", "eco", "--dataset", str(bad)], llm_data_dir)
    assert r.returncode == 2 and "lacks non-empty string" in r.stderr
    assert "loading the model" not in r.stderr


@pytest.mark.slow
def test_vectors_check_verb_reports_json_and_a_plot(llm_data_dir, tmp_path):
    png = tmp_path / "check.png"
    # safety: the smallest built-in set (45 pairs, against 166 for healthiness)
    r = run_cli(["vectors", "check", "safety", "--layers", "2,12", "--json",
                 "--plot", str(png)], llm_data_dir)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["check"]["layers"] == [2, 12] and out["verdict"]["ok"] is True
    assert out["check"]["n_pairs"] == len(builtin_dataset("safety")[0])
    assert png.stat().st_size > 0


def test_a_builtin_vector_of_an_older_dataset_is_retrained_and_a_users_is_not(engine):
    vector = engine.vectors["healthiness"]
    assert "healthiness" not in engine.missing_builtin_concepts()
    saved = dict(vector.meta)
    try:
        vector.meta["dataset_hash"] = "0" * 64           # trained on an older healthiness.json
        assert "healthiness" in engine.missing_builtin_concepts()
        vector.meta["dataset_path"] = "/home/me/my_pairs.json"     # the user's own file
        assert "healthiness" not in engine.missing_builtin_concepts()
    finally:
        vector.meta.clear()
        vector.meta.update(saved)
