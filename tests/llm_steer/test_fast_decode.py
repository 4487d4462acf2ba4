"""The fast decoder (4-bit weights, static KV cache) against the float32 model.

Unit tests on synthetic weights first (no model), then the real default model: its Q4_1
weights are reproduced exactly, its steered greedy decoding agrees with float32 wherever
float32 itself is not at a near-tie, and choose/project never use it.
"""
from __future__ import annotations

import pytest
import torch

from schemas.llm import ProjectItem, Steering
from services.llm_steer.fast_decode import (
    GROUP,
    Bf16Linear,
    FastKV,
    Int4Linear,
    Int8AsInt4Linear,
    Int8RowLinear,
    _int4_groups,
    bf16_products_available,
    decoder_agreement,
)
from services.llm_steer.sweep import HELD_OUT, NEUTRAL

H = "healthiness"
_BF16_OK, _BF16_WHY = bf16_products_available()
#: the bfloat16 passes' tests: only where the CPU multiplies bfloat16 natively
needs_bf16_products = pytest.mark.skipif(not _BF16_OK, reason=_BF16_WHY)


def _q4_1_grid(n: int, k: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights as a Q4_1 file holds them: d*q + m per block of 32, d and m float16."""
    g = torch.Generator().manual_seed(seed)
    q = torch.randint(0, 16, (n, k // GROUP, GROUP), generator=g)
    q[..., 0], q[..., 1] = 0, 15                     # the quantizer puts min and max on 0 and 15
    d = (torch.rand(n, k // GROUP, 1, generator=g) * 0.01 + 1e-3).half().float()
    m = (-torch.rand(n, k // GROUP, 1, generator=g) * 0.08).half().float()
    return (d * q + m).reshape(n, k), q.reshape(n, k)


def test_int4_codes_reproduce_a_q4_1_grid_exactly():
    w, q = _q4_1_grid(64, 128)
    codes, scale, zero, err = _int4_groups(w)
    assert err == 0.0
    assert torch.equal(codes, q.to(torch.int32))
    lin = Int4Linear(codes, scale, zero)
    x = torch.randn(3, 2, 128)
    y = lin(x).float()
    ref = x @ w.t()
    assert y.shape == (3, 2, 64)
    # Only bfloat16 rounding of activations, scales and outputs (2^-9 relative).
    assert (y - ref).abs().max() <= 2e-2 * ref.abs().max()


def test_lm_head_codes_reproduce_a_q8_0_grid_exactly():
    g = torch.Generator().manual_seed(1)
    q = torch.randint(-127, 128, (96, 64 // GROUP, GROUP), generator=g)
    q[..., 0] = 127
    d = (torch.rand(96, 64 // GROUP, 1, generator=g) * 0.01 + 1e-3).half().float()
    w = (d * q).reshape(96, 64)
    head = Int8AsInt4Linear(w)
    assert head.max_error == 0.0
    x = torch.randn(5, 64)
    ref = x @ w.t()
    assert (head(x) - ref).abs().max() <= 2e-2 * ref.abs().max()


@needs_bf16_products
def test_bf16_weights_round_a_q4_1_grid_to_bfloat16_only():
    w, _ = _q4_1_grid(64, 128)
    lin = Bf16Linear(w)
    # Q4_1 levels need more than bfloat16's 8 significant bits: most of them round, by at
    # most half a unit in the last place, 2^-8 of the matrix's largest weight.
    assert 0 < lin.max_error <= 2 ** -8
    assert lin.exact_fraction < 1
    x = torch.randn(3, 17, 128)
    y = lin(x).float()
    ref = x @ w.t()
    assert y.shape == (3, 17, 64)
    assert (y - ref).abs().max() <= 2e-2 * ref.abs().max()


def test_fast_kv_checks_its_inputs():
    kv = FastKV(num_layers=2, batch=1, kv_heads=1, capacity=4, head_dim=8)

    class Layer:
        keys = torch.zeros(1, 1, 3, 8)
        values = torch.zeros(1, 1, 3, 8)

    class Cache:
        layers = [Layer(), Layer()]
    with pytest.raises(ValueError, match="does not match"):
        FastKV.from_cache(Cache(), torch.ones(2, 3), capacity=8)
    copied = FastKV.from_cache(Cache(), torch.tensor([[0, 1, 1]]), capacity=8)
    assert copied.length == 3 and copied.valid[0, :3].tolist() == [False, True, True]
    assert kv.capacity == 4


# ---------------------------------------------------------------- the real default model
def test_default_model_weights_are_reproduced_exactly(engine):
    assert engine.fast is not None, engine.fast_reason
    # Every block Linear is a Q4_1 grid, the tied LM head a Q8_0 grid: the 4-bit codes
    # give back the float32 weights bit for bit (only the bf16 arithmetic rounds).
    assert engine.fast.max_error == 0.0
    assert engine.fast.lm_head_error == 0.0


#: The fixed prompt set: the sweep's neutral prompts and three held-out snack prompts.
PROMPTS = NEUTRAL + [p for p, _, _ in HELD_OUT[:3]]


def assert_agrees_except_at_near_ties(result) -> None:
    """The agreement bounds (docs/steering.md, "Fast decoding"): >= 97 % of greedy picks,
    two thirds of the continuations identical, every flip where float32's top two are
    within 0.25 logits, next-token total variation < 0.05 (mean < 0.01)."""
    picks = sum(r.agreeing for r in result) / sum(r.new_tokens for r in result)
    identical = sum(r.first_difference is None for r in result)
    gaps = [g for r in result for g in r.gaps]
    assert picks >= 0.97, picks
    assert identical >= len(result) * 2 // 3, [r.first_difference for r in result]
    assert max(gaps, default=0.0) < 0.25, gaps
    assert max(r.max_tv for r in result) < 0.05
    assert sum(r.mean_tv for r in result) / len(result) < 0.01


def test_fast_decoding_agrees_with_float32_except_at_near_ties(engine):
    """Greedy steered decoding at alpha -1.5, 0, +1.5, all rows in one batch (per-row
    alphas), the fast decoder teacher-forced along float32's greedy path."""
    rows = [Steering(alpha={H: a}) if a else None for a in (-1.5, 0.0, 1.5) for _ in PROMPTS]
    prompts = PROMPTS * 3
    result = decoder_agreement(engine, prompts, rows, new_tokens=16)
    assert_agrees_except_at_near_ties(result)
    # Steering acts in the fast decoder: the steered rows' float32 paths differ from the
    # unsteered ones, and the fast decoder still agrees with each.
    texts = engine.generate(prompts, rows, max_new_tokens=16, stop=[], use_prefix_cache=False)
    assert texts[0].text != texts[len(PROMPTS)].text != texts[2 * len(PROMPTS)].text


@needs_bf16_products
def test_draft_passes_and_fast_prompts_agree_with_float32_except_at_near_ties(engine):
    """The bfloat16 arithmetic (bfloat16 weights, the KV cache): the prompt through the fast
    decoder and the whole float32 greedy path read in one pass, as generate's prompt and
    a lookup draft's verification are. The same bounds as the one-token steps."""
    assert engine.fast is not None and engine.fast.bf16_tokens > 0
    rows = [Steering(alpha={H: a}) if a else None for a in (-1.5, 0.0, 1.5) for _ in PROMPTS]
    result = decoder_agreement(engine, PROMPTS * 3, rows, new_tokens=16, one_pass=True,
                               fast_prefill=True)
    assert_agrees_except_at_near_ties(result)


@needs_bf16_products
def test_fast_prefill_switch(engine, monkeypatch):
    """generate's prompt runs on the fast decoder; STEERPOSER_LLM_FAST_PREFILL=false puts
    it back on the float32 model."""
    calls = []
    real = engine._prefill
    monkeypatch.setattr(engine, "_prefill", lambda *a: calls.append(1) or real(*a))
    engine.generate(["My favourite snack is"], max_new_tokens=2)
    assert calls == []
    monkeypatch.setattr(engine.settings, "fast_prefill", False)
    engine.generate(["My favourite snack is"], max_new_tokens=2)
    assert calls == [1]


def test_greedy_draft_passes_pick_the_same_tokens_with_the_int8_head(engine, monkeypatch):
    """A greedy draft's verification (``picks_only``) may take the approximate int8 head
    (a CPU without AMX); after the exact re-score, every position picks what the exact
    head picks. Forced on here, so the check runs on every CPU."""
    fast = engine.fast
    assert fast is not None
    monkeypatch.setattr(fast, "lm_head_rows",
                        fast.lm_head_rows or Int8RowLinear(fast.lm_head_weight))
    monkeypatch.setattr(fast, "lm_head_bf16", None)
    tok = engine.lm.tokenizer
    compared = 0
    for prompt, alpha in zip(PROMPTS, (-1.5, 0.0, 1.5) * len(PROMPTS)):
        steering = Steering(alpha={H: alpha}) if alpha else None
        path = engine.generate([prompt], steering, max_new_tokens=16, stop=[],
                               use_prefix_cache=False)[0].text
        ids = torch.tensor([tok(prompt + path, add_special_tokens=False)["input_ids"]])
        positions = torch.arange(ids.shape[1]).unsqueeze(0)
        plan = engine._prepare([prompt], engine._row_steering(steering, 1), False, None, [],
                               None, False, 0)[2]
        offsets = {layer: t.float() for layer, t in plan.offsets.items()}
        picks = {}
        for picks_only in (False, True):
            kv = fast.new_kv(1, ids.shape[1] + 1)
            logits = fast.forward(ids, positions, kv, offsets, last_only=False,
                                  picks_only=picks_only)
            picks[picks_only] = logits.argmax(-1)
        assert torch.equal(picks[True], picks[False]), prompt
        compared += ids.shape[1]
    assert compared > 100


def test_choose_and_project_never_use_the_fast_decoder(engine, monkeypatch):
    s = Steering(alpha={H: 1.5})
    prompt, good, bad = HELD_OUT[0]
    with_fast = engine.choose(prompt, [good, bad], s, use_prefix_cache=False).options
    proj_fast = engine.project([ProjectItem(query=prompt, continuation=good)], [H])
    monkeypatch.setattr(engine, "fast", None)
    assert engine.choose(prompt, [good, bad], s, use_prefix_cache=False).options == with_fast
    assert engine.project([ProjectItem(query=prompt, continuation=good)], [H]) == proj_fast


def test_fast_decoder_switch_and_reason(engine):
    from services.llm_steer.fast_decode import build_fast_decoder

    class NotLlama(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.config = type("Config", (), {"model_type": "gpt2"})()
    fast, why = build_fast_decoder(NotLlama())
    assert fast is None and "gpt2" in why
