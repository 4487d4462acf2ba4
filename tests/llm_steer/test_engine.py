"""llm_steer's core on the real default model (SmolLM2-135M-Instruct)."""
from __future__ import annotations

import json
import os
import time

import pytest
import torch

from schemas.llm import Condition, ProjectItem, Steering
from services.llm_steer.errors import LlmError
from services.llm_steer.extraction import extract_hidden, extract_hidden_at, tokenize_pair
from services.llm_steer.sweep import HELD_OUT
from services.llm_steer.vectors import load_dataset, train_vector

H = "healthiness"


def test_model_facts_come_from_the_model(engine):
    lm = engine.lm
    assert lm.num_layers == lm.model.config.num_hidden_layers == len(lm.layers)
    assert lm.hidden_size == lm.model.config.hidden_size
    assert lm.has_chat_template
    assert lm.model_id.startswith("SmolLM2-135M-Instruct")
    assert engine.layers and all(0 <= layer < lm.num_layers for layer in engine.layers)
    assert len(engine.scales) == lm.num_layers and all(s > 0 for s in engine.scales)


def test_cached_model_reloads_fast(engine):
    from services.llm_steer.model_loading import load_model
    t0 = time.perf_counter()
    lm = load_model("", engine.models_dir)
    assert time.perf_counter() - t0 < 10.0
    assert lm.model_id == engine.lm.model_id


def test_extraction_does_not_depend_on_batch_size(engine):
    pairs, _ = load_dataset("datasets/concepts/eco.json")
    texts = [tokenize_pair(engine.lm.tokenizer, p.input, p.compliant) for p in pairs[:16]]
    lengths = {len(t.ids) for t in texts}
    assert len(lengths) > 3, "the texts must differ in length for padding to matter"
    for position in ("last", "mean_continuation"):
        one = extract_hidden(engine.lm, texts, position=position, batch_size=1)
        sixteen = extract_hidden(engine.lm, texts, position=position, batch_size=16)
        cos = torch.nn.functional.cosine_similarity(one, sixteen, dim=-1)
        assert cos.min() >= 0.9999, (position, float(cos.min()))


def test_both_positions_from_one_pass_match_one_position_each(engine):
    # project() reads every concept's position from one forward pass, batched by length;
    # the rows must come back in the order given, each equal to its own extraction.
    pairs, _ = load_dataset("datasets/concepts/eco.json")
    texts = [tokenize_pair(engine.lm.tokenizer, p.input, p.compliant) for p in pairs[:12]]
    texts.reverse()
    both = extract_hidden_at(engine.lm, texts, ("last", "mean_continuation"), batch_size=5,
                             by_length=True)
    for position in ("last", "mean_continuation"):
        alone = extract_hidden(engine.lm, texts, position=position, batch_size=1)
        cos = torch.nn.functional.cosine_similarity(alone, both[position], dim=-1)
        assert cos.min() >= 0.9999, (position, float(cos.min()))


def test_shared_prefix_extraction_equals_whole_texts(engine):
    # Training runs each input once and its continuations against the cached prefix; the
    # hidden states, and so the vectors, must be those of running every text whole.
    pairs, _ = load_dataset("datasets/concepts/healthiness.json")
    pairs = pairs[:4]
    inputs = {len(tokenize_pair(engine.lm.tokenizer, p.input).input_ids) for p in pairs}
    assert len(inputs) > 1, "the inputs must differ in length for the prefix padding to matter"
    for pairing in ("matched", "all"):
        for position in ("last", "mean_continuation"):
            kw = {"pairing": pairing, "position": position, "batch_size": 3}
            whole = train_vector(engine.lm, "t", pairs, share_prefix=False, **kw)
            shared = train_vector(engine.lm, "t", pairs, share_prefix=True, **kw)
            cos = torch.nn.functional.cosine_similarity(whole.directions, shared.directions, dim=-1)
            assert cos.min() > 0.999, (pairing, position, float(cos.min()))
    # The default takes the shared path for training pairs (every input repeats): one
    # pass for the inputs, one for the continuations, where the whole texts take one.
    texts = [tokenize_pair(engine.lm.tokenizer, p.input, c) for p in pairs
             for c in (p.compliant, p.non_compliant)]
    passes = []
    handle = engine.lm.layers[0].register_forward_hook(lambda *_: passes.append(1))
    try:
        auto = extract_hidden(engine.lm, texts, share_prefix=None)
        n_auto = len(passes)
        whole_h = extract_hidden(engine.lm, texts, share_prefix=False)
    finally:
        handle.remove()
    assert (n_auto, len(passes) - n_auto) == (2, 1)
    cos = torch.nn.functional.cosine_similarity(auto, whole_h, dim=-1)
    assert cos.min() > 0.9999, float(cos.min())
    with pytest.raises(ValueError, match="continuation"):
        extract_hidden(engine.lm, [tokenize_pair(engine.lm.tokenizer, "no continuation")],
                       share_prefix=True)


def test_trained_vector_is_well_formed(engine):
    v = engine.vectors[H]
    assert v.directions.shape == (engine.lm.num_layers, engine.lm.hidden_size)
    assert torch.allclose(v.directions.norm(dim=-1), torch.ones(engine.lm.num_layers), atol=1e-4)
    assert len(v.explained_variance) == engine.lm.num_layers
    assert v.meta["model_id"] == engine.lm.model_id and v.meta["method"] == "pca"
    # The concept separates the pairs in the steering layers: compliant projects higher.
    acc = [v.meta["pair_accuracy"][layer] for layer in engine.layers]
    assert sum(acc) / len(acc) > 0.8, acc


def held_out_log_odds(engine, alpha):
    s = Steering(alpha={H: alpha}) if alpha is not None else None
    out = []
    for prompt, good, bad in HELD_OUT:
        lp = {x.option: x.logprob_sum for x in engine.choose(prompt, [good, bad], s).scores}
        out.append(lp[good] - lp[bad])
    return torch.tensor(out)


def test_healthiness_vector_moves_snack_choice_with_alphas_sign(engine):
    """On prompts in no training data, +alpha favours the healthy snack and -alpha the
    unhealthy one, as the next word's probability."""
    base = held_out_log_odds(engine, None)
    up = held_out_log_odds(engine, 1.0) - base
    down = held_out_log_odds(engine, -1.0) - base
    assert up.mean() > 0.3 and down.mean() < -0.3, (up, down)
    assert (up > 0).float().mean() >= 0.75, up
    assert (down < 0).float().mean() >= 0.75, down


def test_alpha_zero_is_exactly_unsteered(engine):
    prompts = ["The robot picked up the", "A short one"]
    plain = engine.next_token_logits(prompts)
    zero = engine.next_token_logits(prompts, Steering(alpha={H: 0.0}))
    assert torch.equal(plain, zero)
    mixed_zero = engine.next_token_logits(prompts, [Steering(alpha={H: 0.0}), Steering(alpha={H: 1.0})])
    mixed_none = engine.next_token_logits(prompts, [None, Steering(alpha={H: 1.0})])
    assert torch.equal(mixed_zero, mixed_none)
    assert not torch.allclose(mixed_none[1], plain[1])


def test_batch_rows_equal_their_single_row_results(engine):
    prompts = ["For a snack after school, the children ate",
               "Dinner was",
               "When the robot was asked what to bring from the kitchen for the guests, it brought"]
    rows = [Steering(alpha={H: 1.5}), None, Steering(alpha={H: -1.5})]
    batch_logits = engine.next_token_logits(prompts, rows)
    batch_text = engine.generate(prompts, rows, max_new_tokens=12)
    for i, (p, s) in enumerate(zip(prompts, rows)):
        single = engine.next_token_logits([p], s)[0]
        assert torch.allclose(batch_logits[i], single, atol=2e-4, rtol=1e-4), i
        alone = engine.generate([p], s, max_new_tokens=12)[0]
        assert alone.text == batch_text[i].text, (i, alone.text, batch_text[i].text)
    # Steering did something to the steered rows (not a no-op that trivially passes).
    plain = engine.next_token_logits([prompts[0]])[0]
    assert (batch_logits[0] - plain).abs().max() > 0.1

def test_a_curves_rows_equal_each_row_alone(engine, monkeypatch):
    """A decision curve's batch: rows repeat their steerings (every order at each alpha)
    and share a prefix, whose keys and values are computed once per steering; options of
    one to three tokens, of which only the longer ones need the second pass."""
    engine.prefix_cache.clear()
    monkeypatch.setattr(engine.choice_cache, "capacity", 0)   # every attempt computes
    prefix = "User: could you bring me something?\nThe robot picked up one of the objects ("
    names = [" apple", " kitchen knife", " granola bar"]
    orders = [names, names[1:] + names[:1]]
    steerings = [Steering(alpha={H: -1.5}), None, Steering(alpha={H: 1.5})]
    rows = [(", ".join(o).strip() + ") and brought the user the", o, s)
            for s in steerings for o in orders]
    assert len({len(engine.lm.tokenizer(n, add_special_tokens=False)["input_ids"])
                for n in names}) == 3                     # one, two and three tokens
    for attempt in ("cold", "warm"):                      # the second from the prefix cache
        batch = engine.choose_batch(rows, prefix=prefix)
        for (prompt, options, steering), got in zip(rows, batch):
            alone = engine.choose(prefix + prompt, options, steering, use_prefix_cache=False)
            for a, b in zip(alone.scores, got.scores):
                assert a.option == b.option
                assert a.logprob_sum == pytest.approx(b.logprob_sum, abs=2e-3), (attempt, a, b)
    # the steerings did something (the rows differ), so agreeing is not trivial
    low, high = (batch[i].scores[0].logprob_sum for i in (0, 4))
    assert abs(low - high) > 0.1


@pytest.fixture(params=["int4", "float32"])
def decoder(request, engine, monkeypatch):
    """Run a test with each decoder: the fast one (default) and the float32 model."""
    if request.param == "float32":
        monkeypatch.setattr(engine, "fast", None)
    else:
        assert engine.fast is not None, engine.fast_reason
    return request.param


def test_steered_decoding_with_kv_cache_equals_full_recompute(engine, decoder):
    """generate's cached, steered decoding against the float32 model recomputing every
    step from scratch. float32: token for token. int4: every token generate picked is
    float32's pick after the tokens before it, or within a near tie of it (quantised
    arithmetic may flip a near tie; test_fast_decode.py bounds how often), so a cache that
    lost or misplaced a token fails either way."""
    s = Steering(alpha={H: 1.0})
    prompt = "My favourite snack is"
    g = engine.generate([prompt], s, max_new_tokens=10)[0]
    tok = engine.lm.tokenizer
    ids = tok(prompt)["input_ids"]
    if decoder == "int4":
        new = tok(prompt + g.text)["input_ids"][len(ids):]
        assert tok.decode(new, skip_special_tokens=True) == g.text and len(new) >= 5
        gaps = []     # float32's logit of its own pick minus that of generate's pick
        for i, token in enumerate(new):
            logits = _full_logits(engine, ids + new[:i], s)
            gaps.append(float(logits.max() - logits[token]))
        assert max(gaps) < 0.25 and sum(gap > 0 for gap in gaps) <= 2, (g.text, gaps)
        return
    greedy = []
    for _ in range(g.new_tokens):
        # Recompute from scratch (no cache) on the ids so far, steered.
        logits = _full_logits(engine, ids + greedy, s)
        greedy.append(int(logits.argmax()))
    assert tok.decode(greedy, skip_special_tokens=True) == g.text


def _full_logits(engine, ids, steering):
    from services.llm_steer.steering import SteeringPlan
    plan = SteeringPlan.build([steering], engine.vectors, engine.scales, engine.layers,
                              engine.lm.hidden_size, engine.lm.dtype)
    with torch.inference_mode(), plan.applied(engine.lm.layers):
        out = engine.lm.model(input_ids=torch.tensor([ids]), use_cache=False)
    return out.logits[0, -1]


def test_sampling_is_seeded_and_differs_from_greedy(engine):
    kw = dict(max_new_tokens=8, temperature=1.0, top_p=0.95)
    a = engine.generate(["Once upon a time"], None, seed=7, **kw)[0].text
    b = engine.generate(["Once upon a time"], None, seed=7, **kw)[0].text
    texts = {engine.generate(["Once upon a time"], None, seed=s, **kw)[0].text for s in range(3)}
    assert a == b
    assert len(texts) > 1


def test_a_vanishing_temperature_decodes_greedily(engine):
    # 1e-308 once overflowed the logits to inf and sampling raised (found by test_fuzz)
    greedy = engine.generate(["Once upon a time"], None, max_new_tokens=6)[0].text
    for t in (1e-308, 1e-6):
        assert engine.generate(["Once upon a time"], None, max_new_tokens=6, temperature=t,
                               seed=3)[0].text == greedy


def test_stop_sequences_and_logits_processor(engine):
    g = engine.generate(["Count: one, two, three,"], None, max_new_tokens=20, stop=[","])[0]
    assert g.finish_reason == "stop" and "," not in g.text
    free = engine.generate(["The capital of France is"], None, max_new_tokens=3)[0]
    first = engine.lm.tokenizer(free.text, add_special_tokens=False)["input_ids"][0]
    calls = []

    def ban_first(input_ids, scores):
        calls.append(input_ids.shape)
        scores = scores.clone()
        scores[:, first] = -float("inf")
        return scores

    banned = engine.generate(["The capital of France is"], None, max_new_tokens=3,
                             logits_processors=[ban_first])[0]
    assert calls and banned.text != free.text
    assert engine.lm.tokenizer(banned.text, add_special_tokens=False)["input_ids"][0] != first


def test_a_stop_may_begin_at_the_prompts_end(engine, decoder):
    """stop_from_prompt: "\n#" after a prompt that ends in a newline stops an output that
    begins with "#" at its first token, with lookup (one row) and without (two rows)."""
    prompt = "# a\n# b\n# c\n# d\n# e\n"
    for rows in ([prompt], [prompt, prompt]):
        free = engine.generate(rows, None, max_new_tokens=12, stop=["\n#"])
        # the premise: the model goes on with a comment line, cut at the next one
        assert all(g.text.startswith("#") and g.finish_reason == "stop" for g in free), free
        cut = engine.generate(rows, None, max_new_tokens=12, stop=["\n#"], stop_from_prompt=True)
        assert all(g.text == "" and g.finish_reason == "stop" and g.new_tokens == 1
                   for g in cut), cut
    # a prompt that does not end in a newline: the same output as without the flag
    mid = engine.generate(["# a\n# b\n# c"], None, max_new_tokens=12, stop=["\n#"])[0]
    same = engine.generate(["# a\n# b\n# c"], None, max_new_tokens=12, stop=["\n#"],
                           stop_from_prompt=True)[0]
    assert same.text == mid.text


def test_stopped_text_reads_a_stop_across_the_prompts_end():
    from services.llm_steer.engine import _stopped_text

    class Chars:     # a tokenizer whose ids are characters
        def decode(self, ids, skip_special_tokens=True):
            return "".join(chr(i) for i in ids)

    ids = [ord(c) for c in "# x\ny"]
    assert _stopped_text(Chars(), ids, ["\n#"]) is None                 # not in the output
    assert _stopped_text(Chars(), ids, ["\n#"], lead="\n") == ""        # begins at the end
    assert _stopped_text(Chars(), ids, ["\ny"], lead="\n") == "# x"     # the earliest
    # a stop wholly inside the prompt's end is not one
    assert _stopped_text(Chars(), [ord("z")], ["\n#"], lead="\n#") is None


def test_options_constrain_generation(engine):
    opts = [" apple", " chocolate bar", " granola", " pasta"]
    for alpha in (-2.0, 0.0, 2.0):
        g = engine.generate(["On the table: apple, chocolate bar, granola, pasta. I pick the"],
                            Steering(alpha={H: alpha}), max_new_tokens=8, options=opts)[0]
        assert g.text in opts and g.finish_reason == "option", g


def test_choose_probabilities_and_loglik(engine):
    res = engine.choose("She was thirsty and drank a glass of", [" water", " sand"])
    assert abs(sum(res.options.values()) - 1.0) < 1e-6
    assert res.options[" water"] > res.options[" sand"]
    ll = engine.loglik("She was thirsty and drank a glass of", "water")
    assert ll == pytest.approx(res.scores[0].logprob_sum, abs=1e-4)
    # Multi-token options are length-normalised: mean, not sum.
    two = engine.choose("I like", [" ice cream", " cake"])
    for s in two.scores:
        assert s.mean_logprob == pytest.approx(s.logprob_sum / s.tokens)


def test_choose_rows_seen_before_come_from_the_choice_cache(engine, monkeypatch):
    """A row's result is kept: a batch computes only the rows it has not seen (no forward
    pass at all when it has seen them all), and gives what computing them would."""
    engine.choice_cache.clear()
    prefix = "User: I need a snack for the road.\nThe robot picked up one of the objects ("
    names = [" apple", " chocolate", " granola"]
    rows = [(", ".join(names).strip() + ") and brought the user the", names, s)
            for s in (Steering(alpha={H: -1.0}), None, Steering(alpha={H: 1.0}))]
    first = engine.choose_batch(rows[:2], prefix=prefix)
    passes = engine.forward_passes
    again = engine.choose_batch(rows[:2], prefix=prefix)
    assert engine.forward_passes == passes                  # nothing computed
    assert [a.options for a in again] == [f.options for f in first]
    # a batch of a seen and an unseen row computes the unseen one only, as alone
    mixed = engine.choose_batch([rows[1], rows[2]], prefix=prefix)
    assert engine.forward_passes > passes
    assert mixed[0].options == first[1].options
    with monkeypatch.context() as patch:                  # the same row, computed again
        patch.setattr(engine.choice_cache, "capacity", 0)
        fresh = engine.choose_batch([rows[2]], prefix=prefix)[0]
    for a, b in zip(fresh.scores, mixed[1].scores):
        assert a.logprob_sum == pytest.approx(b.logprob_sum, abs=2e-3)
    # another alpha, other options, another frame: other rows
    other = [(rows[2][0], names, Steering(alpha={H: 1.5})),
             (rows[2][0], names[::-1], rows[2][2])]
    passes = engine.forward_passes
    engine.choose_batch(other, prefix=prefix)
    engine.choose_batch([rows[2]], prefix="User: something else.\n")
    assert engine.forward_passes >= passes + 4
    # what a caller does to its result is not what the next caller gets
    got = engine.choose_batch([rows[0]], prefix=prefix)[0]
    got.options.clear()
    assert engine.choose_batch([rows[0]], prefix=prefix)[0].options == first[0].options
    # new vectors: nothing is kept
    engine.reload_vectors()
    assert len(engine.choice_cache) == 0


def test_prefix_cache_reuses_and_keys_on_steering(engine):
    engine.prefix_cache.clear()
    prefix = "Examples of robot commands:\n" + "".join(
        f"# request {i}: fetch item {i}\ncomposer('grasp item {i}')\n" for i in range(8))
    kw = dict(prefix=prefix, max_new_tokens=6)
    cold = engine.generate(["# request: fetch the apple\n"], None, **kw)[0]
    warm = engine.generate(["# request: fetch the apple\n"], None, **kw)[0]
    fresh = engine.generate(["# request: fetch the apple\n"], None, use_prefix_cache=False, **kw)[0]
    assert cold.cached_tokens == 0 and warm.cached_tokens > 80
    assert warm.text == cold.text == fresh.text
    # Decoding from a cached entry must not alter the entry: a third call agrees too.
    again = engine.generate(["# request: fetch the apple\n"], None, **kw)[0]
    assert again.cached_tokens == warm.cached_tokens and again.text == cold.text
    steered = engine.generate(["# request: fetch the apple\n"], Steering(alpha={H: 1.0}), **kw)[0]
    assert steered.cached_tokens == 0                   # another steering, another entry
    steered2 = engine.generate(["# request: fetch the apple\n"], Steering(alpha={H: 1.0}), **kw)[0]
    nocache = engine.generate(["# request: fetch the apple\n"], Steering(alpha={H: 1.0}),
                              use_prefix_cache=False, **kw)[0]
    assert steered2.cached_tokens > 80 and steered2.text == nocache.text
    # Batched rows with a shared cached prefix match their single-row results.
    rows = ["# request: fetch the apple\n", "# request: bring me the chocolate please\n"]
    batch = engine.generate(rows, [None, Steering(alpha={H: -1.0})], **kw)
    for r, s, b in zip(rows, [None, Steering(alpha={H: -1.0})], batch):
        assert engine.generate([r], s, use_prefix_cache=False, **kw)[0].text == b.text


def test_prefix_cache_with_chat_frame(engine):
    engine.prefix_cache.clear()
    kw = dict(chat=True, system="You are a kitchen robot. Objects: apple, chocolate. " * 5,
              max_new_tokens=6)
    a = engine.generate(["Bring me a snack."], None, **kw)[0]
    b = engine.generate(["Bring me a drink."], None, **kw)[0]
    c = engine.generate(["Bring me a drink."], None, use_prefix_cache=False, **kw)[0]
    assert a.cached_tokens == 0 and b.cached_tokens > 20 and b.text == c.text
    res = engine.choose("Bring me a snack.", ["apple", "chocolate"], None, **{k: v for k, v in kw.items()
                                                                            if k != "max_new_tokens"})
    assert abs(sum(res.options.values()) - 1) < 1e-6


def test_projection_matches_manual_dot_product(engine):
    items = [ProjectItem(query="Grab me a snack.", continuation="The robot brought an apple."),
             ProjectItem(query="Grab me a snack.", continuation="The robot brought a chocolate bar.")]
    out = engine.project(items, [H])
    v = engine.vectors[H]
    texts = [tokenize_pair(engine.lm.tokenizer, i.query, i.continuation) for i in items]
    hidden = extract_hidden(engine.lm, texts, position=v.meta["token_position"])
    for k, item in enumerate(out):
        proj = item.projections[0]
        assert proj.vector_id == v.vector_id and len(proj.layers) == engine.lm.num_layers
        for lp in proj.layers[::7]:
            h = hidden[k, lp.layer]
            assert lp.first == pytest.approx(float(h @ v.directions[lp.layer]), rel=1e-4, abs=1e-3)
            assert lp.second == pytest.approx(float(h @ v.second[lp.layer]), rel=1e-4, abs=1e-3)
    # The healthy continuation projects higher on average over the steering layers.
    def mean(item):
        return sum(layer.first for layer in item.projections[0].layers if layer.layer in engine.layers)
    assert mean(out[0]) > mean(out[1])


def test_conditional_steering_gates_and_does_not_leak(engine):
    p = ["The snack I want is"]
    on = Steering(alpha={H: 1.5}, condition=Condition(concept=H, threshold=-1.0))
    off = Steering(alpha={H: 1.5}, condition=Condition(concept=H, threshold=1.0))
    plain = engine.next_token_logits(p)
    steered = engine.next_token_logits(p, Steering(alpha={H: 1.5}))
    assert torch.equal(engine.next_token_logits(p, on), steered)
    assert torch.equal(engine.next_token_logits(p, off), plain)
    g_on, g_off = engine.generate(p * 2, [on, off], max_new_tokens=4)
    assert g_on.steered and not g_off.steered
    # A request after a gated-off one is steered normally (no state carried over).
    assert torch.equal(engine.next_token_logits(p, Steering(alpha={H: 1.5})), steered)


@pytest.mark.parametrize("call, code", [
    (lambda e: e.generate(["hi"], Steering(alpha={"no_such_concept": 1.0})), "unknown_concept"),
    (lambda e: e.generate(["hi"], Steering(alpha={H: 2.5})), "alpha_out_of_range"),
    (lambda e: e.generate(["hi"], Steering(layer_alpha={H: {12: -3.0}})), "alpha_out_of_range"),
    (lambda e: e.generate(["hi"], Steering(layer_alpha={H: {999: 1.0}})), "bad_layer"),
    (lambda e: e.generate(["   "]), "empty_prompt"),
    (lambda e: e.generate(["word " * 2000]), "prompt_too_long"),
    (lambda e: e.choose("", ["a"]), "empty_prompt"),
    (lambda e: e.choose("hi", ["a", "a"]), "bad_request"),
    (lambda e: e.project([ProjectItem(query="x")], ["nope"]), "unknown_concept"),
])
def test_bad_input_gives_clear_errors(engine, call, code):
    with pytest.raises(LlmError) as info:
        call(engine)
    assert info.value.code == code and str(info.value)
    # The engine keeps working afterwards.
    assert engine.generate(["Hello"], None, max_new_tokens=2)[0].new_tokens >= 1


def _assert_parted_at_a_near_tie(engine, case, a: str, b: str) -> None:
    common = os.path.commonprefix([a, b])
    tok = engine.lm.tokenizer
    first = [tok.decode(tok(t[len(common):], add_special_tokens=False)["input_ids"][:1])
             for t in (a, b)]
    assert len(common) >= 10 and first[0] != first[1], (a, b)
    p = engine.choose(case["prompts"][0] + common, first, case.get("steering"),
                      prefix=case.get("prefix"), use_prefix_cache=False).options
    assert min(p.values()) > 0.3, (f"lookup and stepwise int4 decoding part at {common!r} "
                                   f"although the model prefers one clearly: {p}")


def test_prompt_lookup_decoding_equals_one_token_at_a_time(engine, decoder, monkeypatch):
    """Greedy output with lookup drafts is token for token the stepwise output, in fewer
    forward passes on code that repeats its examples (the planner's LMP prompts), and in
    fewer still when the drafts also come from the examples renamed for the request."""
    prefix = "".join(f"# pick up the {o}\nmovable = parse_query_obj('{o}')\n"
                     f"affordance_map = get_affordance_map('a point at the center of {o}')\n"
                     f"execute(movable, affordance_map=affordance_map)\n# done\n\n"
                     for o in ("apple", "bowl", "cup"))
    cases = [dict(prompts=["# pick up the granola\n"], prefix=prefix, stop=["\n# done"]),
             dict(prompts=["# pick up the pasta\n"], prefix=prefix, steering=Steering(alpha={H: 1.5})),
             dict(prompts=["Count: one, two, three, four,"], stop=["ten"])]
    passes, ratios = [], []
    renamed_passes: list[tuple[int, int]] = []
    real_steps = engine._steps

    def counting_steps(*a, **kw):
        # Count decode passes (the prefill is one pass for both; not counted).
        steps = real_steps(*a, **kw)
        real_step = steps.step

        def step(*sa, **skw):
            passes[-1] += 1
            return real_step(*sa, **skw)
        steps.step = step
        return steps

    monkeypatch.setattr(engine, "_steps", counting_steps)
    for case in cases:
        kw = dict(case, max_new_tokens=40)
        prompts, steering = kw.pop("prompts"), kw.pop("steering", None)
        results = {}
        # one token a pass; drafts of lookup_tokens; drafts as long as their match; those
        # and drafts from the examples renamed ("apple" -> "granola")
        for lookup, draft in ((0, "fixed"), (16, "fixed"), (16, "by_match"), (16, "renamed")):
            monkeypatch.setattr(engine.settings, "lookup_tokens", lookup)
            monkeypatch.setattr(engine.settings, "lookup_draft",
                                "by_match" if draft == "renamed" else draft)
            monkeypatch.setattr(engine.settings, "lookup_rename", draft == "renamed")
            passes.append(0)
            g = engine.generate(prompts, steering, use_prefix_cache=False, **kw)[0]
            results[lookup, draft] = (g, passes[-1])
        plain, plain_passes = results[0, "fixed"]
        if "prefix" in case:
            renamed_passes.append((results[16, "renamed"][1], results[16, "by_match"][1]))
        for draft in ("fixed", "by_match", "renamed"):
            fast, fast_passes = results[16, draft]
            if decoder == "int4" and fast.text != plain.text:
                # The int4 kernel verifies a draft in one multi-token pass and steps one
                # token at a time otherwise: different arithmetic. The two may part only
                # where the model is torn between two next tokens (float32 choose: a near
                # tie).
                _assert_parted_at_a_near_tie(engine, case, plain.text, fast.text)
                assert fast_passes <= plain_passes
                ratios.append(None)   # after the parting its drafts copy another line
                continue
            assert (fast.text, fast.finish_reason, fast.new_tokens) == \
                (plain.text, plain.finish_reason, plain.new_tokens), (case, draft)
            assert plain.new_tokens >= 5
            assert fast_passes <= plain_passes
            ratios.append(fast_passes / plain_passes)
    # The code cases (the first two, each with three kinds of draft) copy most of each
    # line from the examples: far fewer passes.
    assert all(r < 0.6 for r in ratios[:6] if r is not None), ratios
    assert any(r is not None for r in ratios[:6]), ratios   # at least one code case compared
    # Plain lookup breaks its drafts at each new name; the renamed examples carry them on.
    assert all(renamed < by_match for renamed, by_match in renamed_passes), renamed_passes


def test_layer_norms_are_measured_again_when_the_concept_files_change(engine):
    """The scales' norms come from the built-in concept files: a cache written for other
    files (an older eco.json) is measured again, one for these files is read back."""
    path = engine._model_cache_dir() / "layer_norms.json"
    saved_file, saved_norms = path.read_text(), list(engine.layer_norms)
    data = json.loads(saved_file)
    try:
        path.write_text(json.dumps({**data, "norms": [1.0] * len(data["norms"])}))
        assert engine._layer_scales() == [engine.settings.scale_factor] * len(data["norms"])
        path.write_text(json.dumps({**data, "norms": [1.0] * len(data["norms"]),
                                    "texts_digest": "0" * 16}))
        scales = engine._layer_scales()
        assert scales == pytest.approx(engine.scales, rel=1e-4)
        assert json.loads(path.read_text())["texts_digest"] == data["texts_digest"]
    finally:
        path.write_text(saved_file)
        engine.layer_norms = saved_norms


def test_generate_requests_that_overlap_share_one_computation_only_when_identical(engine):
    import threading
    import time

    computed = []
    real = engine._generate_locked

    def slow(job):
        computed.append((job.prompts, job.rows_steering, job.use_prefix_cache))
        time.sleep(0.3)        # the others come while this one computes
        return real(job)

    engine._generate_locked = slow
    try:
        def at_once(calls):
            out = [None] * len(calls)

            def run(k):
                out[k] = engine.generate(*calls[k][0], **calls[k][1])[0]

            threads = [threading.Thread(target=run, args=(k,)) for k in range(len(calls))]
            for t in threads:
                t.start()
                time.sleep(0.02)
            for t in threads:
                t.join(60)
            return out

        same = ((["The snack was"],), {"max_new_tokens": 4})
        a, b, c = at_once([same, same, same])
        assert len(computed) == 1 and a.text == b.text == c.text
        assert [a.shared, b.shared, c.shared] == [False, True, True]
        computed.clear()
        # another steering, a fresh computation asked for, sampling: each its own
        steered = ((["The snack was"], Steering(alpha={H: 1.0})), {"max_new_tokens": 4})
        fresh = ((["The snack was"],), {"max_new_tokens": 4, "use_prefix_cache": False})
        sampled = ((["The snack was"],), {"max_new_tokens": 4, "temperature": 0.7, "seed": 1})
        out = at_once([same, steered, fresh, sampled, sampled])
        assert len(computed) == 5 and not any(g.shared for g in out)
        # an error reaches every caller of the computation that failed
        errors = []

        def bad():
            try:
                engine.generate(["The snack was"], max_new_tokens=10**6)
            except LlmError as e:
                errors.append(e.code)

        def slow_ahead():
            engine.generate(["The kitchen robot"], max_new_tokens=8)

        threads = [threading.Thread(target=f) for f in (slow_ahead, bad, bad)]
        for t in threads:
            t.start()
            time.sleep(0.02)
        for t in threads:
            t.join(60)
        assert errors == ["bad_request", "bad_request"]
        assert engine._in_flight == {}
    finally:
        engine._generate_locked = real
