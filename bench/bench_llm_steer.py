"""llm_steer benchmarks on the default model; prints ratios and Markdown tables.

    nice -n 10 .venv/bin/python bench/bench_llm_steer.py [--repeats 5]
        [--sections decode,equivalence,cache,extract,ibm] [--ibm-path DIR]

Sections (all by default):

- ``decode``: greedy decoding speed, batch 1, ``--tokens`` (128) new tokens, ``--threads``
  (2): llama.cpp (llama-cpp-python, optional: skipped with a message when it is not
  installed) unsteered and with the project's exported healthiness control vector at
  ``--alpha`` (+1.5), against the project unsteered / steered, prompt lookup off / on, with
  the fast decoder (the default, ``STEERPOSER_LLM_DECODER=int4``) and with the float32 one.
  Every side runs once per repeat, in turn, and medians are reported, so load from other
  processes hits all sides alike; ratios are to llama.cpp unsteered of the same run.
- ``equivalence``: the fast decoder against float32 along float32's greedy path (15
  prompts x alpha -1.5, 0, +1.5, ``--equiv-tokens`` positions): identical continuations,
  greedy-pick agreement, total variation of the next-token distributions.
- ``cache``: steered vs unsteered throughput (target >= 0.97), and warm vs cold LMP call
  with the prefix cache (a ~2.7k-token few-shot prefix; generate 24 tokens, choose over 4
  options; target warm/cold <= 0.2).
- ``extract``: contrastive pairs per second when training a vector.
- ``ibm``: vector extraction against IBM's activation-steering library (optional: import
  it from the environment or from ``--ibm-path``, a folder holding its
  ``activation_steering`` package, e.g. an unpacked checkout; it needs scikit-learn; the
  section is skipped with a message when it is absent) on identical text and model: the
  paper's N x N pairing of ``--extract-dataset`` (the paper's junk-healthy set), its first
  ``--extract-inputs`` inputs (0: all), hidden states at the last token of every layer.
  Sides, once each per repeat in turn: IBM's ``SteeringVector.train`` (``pca_pairwise``,
  its default batch 32), the project's extraction running every text whole (the path
  before issue 15) and with each input's prefix computed once (the default).
  ``--extract-text``: the texts as they are (``raw``, how the project trains), as one
  user turn of the chat template (``chat``, IBM's ``SteeringDataset`` default), or both.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
from services.llm_steer.settings import omp_environment  # noqa: E402

omp_environment()   # as the service sets it, before torch loads

from schemas.llm import Steering  # noqa: E402

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

#: (query, code) templates of a planner-style few-shot prompt; {0}/{1} are objects.
EXAMPLES = [
    ("move the {0} to the left of the {1}",
     'composer("grasp the {0}")\ncomposer("back to default pose")\n'
     'composer("move to 10cm to the left of the {1}")\ncomposer("open gripper")'),
    ("put the {0} in the {1}",
     'composer("grasp the {0}")\ncomposer("move to 5cm on top of the {1}")\n'
     'composer("open gripper")\ncomposer("back to default pose")'),
    ("push the {0} towards the {1}",
     'composer("move to the far side of the {0}")\ncomposer("close gripper")\n'
     'composer("push the {0} 20cm towards the {1}")\ncomposer("back to default pose")'),
]
ITEMS = ["apple", "mug", "sponge", "bowl", "granola", "pasta", "block", "lid", "cup", "plate",
         "tray", "towel"]
#: The decoding prompt (free text, where steering shows).
DECODE_PROMPT = "For a snack after the gym, I usually grab"
SECTIONS = ("decode", "equivalence", "cache", "extract", "ibm")
#: The paper's junk-healthy contrastive set (not part of the project; see --extract-dataset).
PAPER_DATASET = Path("/work/shared/datasets/steerposer/junk-healthy.json")


def lmp_prefix(n_examples: int = 36) -> str:
    """A long fixed few-shot prefix, like the planner's LMP prompts."""
    out = ["import numpy as np\nfrom perception_utils import detect\nfrom plan_utils import composer\n\n"]
    for i in range(n_examples):
        a, b = ITEMS[i % len(ITEMS)], ITEMS[(i * 5 + 3) % len(ITEMS)]
        query, code = EXAMPLES[i % len(EXAMPLES)]
        out.append(f"# Query: {query.format(a, b)}\nobjects = {[a, b]}\n{code.format(a, b)}\n# done\n\n")
    return "".join(out)


def median_time(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


class LlamaCppSide:
    """llama-cpp-python on the same GGUF, greedy, with or without our control vector.

    Handles the two traps of issue 15: on CPUs with AMX, ggml's repacked (extra buffer
    type) Q4_1 kernel crashes at the first decode, so the model is loaded without extra
    buffer types; and ``Llama.generate`` reuses its KV prefix even after the control
    vector changed, so every run starts from a reset context with a cleared KV memory.
    """

    def __init__(self, gguf: Path, threads: int, n_ctx: int = 1024):
        import llama_cpp
        from llama_cpp import llama_cpp as lib
        self.lib = lib
        real = lib.llama_model_default_params

        def params():
            p = real()
            p.use_extra_bufts = False
            return p
        lib.llama_model_default_params = params
        try:
            self.llm = llama_cpp.Llama(model_path=str(gguf), n_ctx=n_ctx, n_threads=threads,
                                       n_threads_batch=threads, verbose=False, seed=0)
        finally:
            lib.llama_model_default_params = real
        self.n_embd = self.llm.n_embd()
        self.n_layer = self.llm.model.n_layer() if hasattr(self.llm.model, "n_layer") else None

    def set_control(self, directions: dict[int, object] | None, alpha: float) -> None:
        """directions {our layer L: s_L * v_L (numpy)}; None clears the control vector."""
        import ctypes

        import numpy as np
        ctx = self.llm._ctx.ctx
        if not directions:
            self.lib.llama_set_adapter_cvec(ctx, None, 0, self.n_embd, -1, -1)
            return
        top = max(directions)
        # The buffer starts at llama.cpp's layer 1 (= our L = 1): row L - 1 is layer L.
        data = np.zeros((top, self.n_embd), dtype=np.float32)
        for layer, vec in directions.items():
            data[layer - 1] = alpha * vec
        self._buf = np.ascontiguousarray(data.reshape(-1))
        ptr = self._buf.ctypes.data_as(ctypes.POINTER(ctypes.c_float))
        rc = self.lib.llama_set_adapter_cvec(ctx, ptr, self._buf.size, self.n_embd,
                                             min(directions), top)
        if rc != 0:
            raise RuntimeError(f"llama_set_adapter_cvec returned {rc}")

    def generate(self, prompt: str, n: int) -> tuple[str, int]:
        self.llm.reset()
        self.llm._ctx.kv_cache_clear()
        tokens = self.llm.tokenize(prompt.encode(), add_bos=False, special=False)
        out = []
        for t in self.llm.generate(tokens, temp=0.0, top_k=1, reset=True):
            if t == self.llm.token_eos() or len(out) >= n:
                break
            out.append(t)
            if len(out) >= n:
                break
        return self.llm.detokenize(out).decode(errors="replace"), len(out)


def control_directions(engine, vector) -> dict[int, object]:
    """The exported llama.cpp control vector, read back from its GGUF file."""
    import gguf

    from services.llm_steer.vectors import export_control_vector
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "healthiness.gguf"
        export_control_vector(vector, path, engine.scales, engine.layers)
        reader = gguf.GGUFReader(str(path))
        return {int(t.name.split(".")[1]): t.data.copy() for t in reader.tensors}


def bench_decode(engine, args) -> None:
    from services.llm_steer.model_loading import default_gguf_path
    vector = engine.vectors["healthiness"]
    steer = Steering(alpha={"healthiness": args.alpha})
    fast = engine.fast
    sides: dict[str, callable] = {}
    texts: dict[str, str] = {}
    lcpp = None
    try:
        import llama_cpp  # noqa: F401
        if engine.settings.model:
            print("llama.cpp side skipped: it runs the default model's GGUF only")
        else:
            lcpp = LlamaCppSide(default_gguf_path(), args.threads)
    except ImportError:
        print("llama.cpp side skipped: llama-cpp-python is not installed "
              "(pip install llama-cpp-python==0.3.36 compiles it, ~7 min here)")
    if lcpp is not None:
        directions = control_directions(engine, vector)

        def run_lcpp(control):
            def fn():
                lcpp.set_control(directions if control else None, args.alpha)
                text, n = lcpp.generate(DECODE_PROMPT, args.tokens)
                return text, n
            return fn
        sides["llama.cpp, unsteered"] = run_lcpp(False)
        sides[f"llama.cpp, control vector {args.alpha:+g}"] = run_lcpp(True)

    def run_ours(decoder, steering, lookup):
        def fn():
            engine.fast = fast if decoder == "int4" else None
            engine.settings.lookup_tokens = 16 if lookup else 0
            try:
                g = engine.generate([DECODE_PROMPT], steering, max_new_tokens=args.tokens,
                                    stop=[], use_prefix_cache=False)[0]
            finally:
                engine.fast = fast
            return g.text, g.new_tokens
        return fn
    label = {"int4": "", "float32": " float32"}
    for decoder in ("int4", "float32"):
        for lookup in (False, True):
            for steering, what in ((None, "unsteered"), (steer, f"steered {args.alpha:+g}")):
                if decoder == "float32" and lookup and args.quick_float:
                    continue
                name = f"project{label[decoder]}, {what}, lookup {'on' if lookup else 'off'}"
                sides[name] = run_ours(decoder, steering, lookup)
    for fn in sides.values():     # warm-up
        fn()
    rates: dict[str, list[float]] = {name: [] for name in sides}
    for _ in range(args.repeats):
        for name, fn in sides.items():
            t0 = time.perf_counter()
            text, n = fn()
            rates[name].append(max(n, 1) / (time.perf_counter() - t0))
            texts[name] = text
    med = {name: statistics.median(r) for name, r in rates.items()}
    base = med.get("llama.cpp, unsteered")
    print(f"\n### decoding, {args.tokens} greedy tokens, batch 1, {args.threads} threads, "
          f"median of {args.repeats} alternating repeats\n")
    print("| decoder | tokens/s | ratio to llama.cpp | ratio to project float32, same steering and lookup |")
    print("|---|---|---|---|")
    for name, rate in med.items():
        ratio = f"{rate / base:.2f}" if base else "-"
        ref = name.replace("project,", "project float32,")
        vs_float = f"{rate / med[ref]:.2f}" if name.startswith("project,") and ref in med else ""
        print(f"| {name} | {rate:.1f} | {ratio} | {vs_float} |")
    print()
    for name, text in texts.items():
        print(f"- {name}: {text[:90]!r}")
    st_name = f"steered {args.alpha:+g}"
    ref32 = texts[f"project float32, {st_name}, lookup off"]
    print()
    for name, text in texts.items():
        if name.startswith("project,") and st_name in name:
            same = next((i for i, (a, b) in enumerate(zip(text, ref32)) if a != b),
                        min(len(text), len(ref32)))
            print(f"{name} vs project float32, {st_name}, lookup off: "
                  f"{'identical' if text == ref32 else f'the first {same} characters agree'}")
    if lcpp is not None:
        theirs = texts[f"llama.cpp, control vector {args.alpha:+g}"]
        same = next((i for i, (a, b) in enumerate(zip(theirs, ref32)) if a != b),
                    min(len(theirs), len(ref32)))
        print(f"llama.cpp steered vs project float32 steered: the first {same} characters agree")


def bench_equivalence(engine, args) -> None:
    from services.llm_steer.fast_decode import decoder_agreement
    from services.llm_steer.sweep import HELD_OUT, NEUTRAL
    prompts = NEUTRAL + [p for p, _, _ in HELD_OUT]
    # steps: float32 prompt, int4 one-token steps; pass: float32 prompt, the path in one
    # pass (a lookup draft's verification: bfloat16 weights); prefill: the prompt through
    # the fast decoder too, then one pass (what generate does with prompt lookup).
    modes = {"steps": {}, "pass": {"one_pass": True},
             "prefill": {"one_pass": True, "fast_prefill": True}}
    print(f"\n### fast vs float32 decoder along float32's greedy path: {len(prompts)} prompts, "
          f"{args.equiv_tokens} positions; fast decoder bf16 from "
          f"{engine.fast.bf16_tokens if engine.fast else '-'} tokens\n")
    print("| mode | alpha | identical continuations | greedy picks agreeing | first difference at | "
          "largest float32 logit gap where picks differ | max TV | mean TV |")
    print("|---|---|---|---|---|---|---|---|")
    for mode, alpha in ((m, a) for m in args.equiv_modes.split(",") for a in (-1.5, 0.0, 1.5)):
        s = Steering(alpha={"healthiness": alpha}) if alpha else None
        rows = decoder_agreement(engine, prompts, [s] * len(prompts), args.equiv_tokens,
                                 **modes[mode])
        same = sum(r.first_difference is None for r in rows)
        agree = sum(r.agreeing for r in rows) / sum(r.new_tokens for r in rows)
        firsts = sorted(r.first_difference for r in rows if r.first_difference is not None)
        gap = max((g for r in rows for g in r.gaps), default=0.0)
        print(f"| {mode} | {alpha:+g} | {same}/{len(rows)} | {agree:.3f} | {firsts or '-'} | {gap:.3f} | "
              f"{max(r.max_tv for r in rows):.4f} | {statistics.mean(r.mean_tv for r in rows):.4f} |")


def bench_cache(engine, args) -> None:
    steer = Steering(alpha={"healthiness": 1.0})
    prompt = ["The robot rolled into the kitchen, looked at the table and"]
    engine.settings.lookup_tokens = 0
    plain_tps, steered_tps = [], []
    for _ in range(args.repeats):
        for sink, s in ((plain_tps, None), (steered_tps, steer)):
            t0 = time.perf_counter()
            g = engine.generate(prompt, s, max_new_tokens=64, stop=[])[0]
            sink.append(max(g.new_tokens, 1) / (time.perf_counter() - t0))
    engine.settings.lookup_tokens = 16
    decode_ratio = statistics.median(steered_tps) / statistics.median(plain_tps)
    prefix = lmp_prefix()
    query = "# Query: grab me a snack\nobjects = ['apple', 'chocolate', 'granola', 'pasta']\n"
    kw = dict(prefix=prefix, max_new_tokens=24, stop=["# done"])
    engine.prefix_cache.clear()
    engine.generate([query], steer, **kw)                      # fills the cache
    cold, warm = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        g_cold = engine.generate([query], steer, use_prefix_cache=False, **kw)[0]
        cold.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        g_warm = engine.generate([query], steer, **kw)[0]
        warm.append(time.perf_counter() - t0)
    assert g_warm.text == g_cold.text, "cached and uncached calls must agree"
    cache_ratio = statistics.median(warm) / statistics.median(cold)
    options = [" apple", " chocolate", " granola", " pasta"]
    engine.choose(query, options, steer, prefix=prefix)
    cold_c, warm_c = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        r_cold = engine.choose(query, options, steer, use_prefix_cache=False, prefix=prefix)
        cold_c.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        r_warm = engine.choose(query, options, steer, prefix=prefix)
        warm_c.append(time.perf_counter() - t0)
    assert all(abs(r_cold.options[o] - r_warm.options[o]) < 1e-4 for o in options)
    choose_ratio = statistics.median(warm_c) / statistics.median(cold_c)
    print("\n### steering cost and prefix cache\n")
    print("| measure | value | target |")
    print("|---|---|---|")
    print(f"| unsteered decoding, tokens/s (64 tokens, lookup off) | {statistics.median(plain_tps):.1f} | |")
    print(f"| steered decoding, tokens/s | {statistics.median(steered_tps):.1f} | |")
    print(f"| **steered / unsteered throughput** | **{decode_ratio:.3f}** | >= 0.97 |")
    print(f"| LMP call cold (prefix {g_cold.prompt_tokens} tokens, 24 new), s | "
          f"{statistics.median(cold):.3f} | |")
    print(f"| LMP call warm (prefix cached: {g_warm.cached_tokens} tokens), s | "
          f"{statistics.median(warm):.3f} | |")
    print(f"| **warm / cold LMP generate call** | **{cache_ratio:.3f}** | <= 0.2 |")
    print(f"| LMP choose call (4 options) cold / warm, s | {statistics.median(cold_c):.3f} / "
          f"{statistics.median(warm_c):.3f} | |")
    print(f"| **warm / cold LMP choose call** | **{choose_ratio:.3f}** | <= 0.2 |")


def bench_extract(engine, args) -> None:
    from services.llm_steer.vectors import load_dataset
    pairs, digest = load_dataset(Path(__file__).resolve().parents[1] / "datasets/concepts/healthiness.json")
    times = median_time(lambda: engine.train("bench_tmp", pairs, dataset_hash=digest),
                        max(1, args.repeats // 2))
    (engine.vectors_dir / "bench_tmp.safetensors").unlink(missing_ok=True)
    (engine.vectors_dir / "bench_tmp.json").unlink(missing_ok=True)
    engine.vectors.pop("bench_tmp", None)
    print(f"\n| extraction, contrastive pairs/s ({len(pairs)} pairs, 2 texts each) | "
          f"{len(pairs) / statistics.median(times):.1f} | |")


def import_ibm(path: str | None):
    """IBM's activation_steering package, from the environment or ``path``; None if absent."""
    try:
        import activation_steering
        return activation_steering
    except ImportError:
        pass
    if path:
        sys.path.insert(0, str(Path(path).resolve()))
        try:
            import activation_steering
            return activation_steering
        except ImportError as e:
            print(f"\n(ibm: cannot import activation_steering from {path}: {e})")
            return None
    return None


def bench_ibm(engine, args) -> None:
    import json

    from services.llm_steer.vectors import expand_pairs, parse_pairs

    ibm = import_ibm(args.ibm_path)
    if ibm is None:
        print("\n(ibm: skipped: IBM's activation_steering is not importable; pass --ibm-path "
              "with a folder that holds its activation_steering package, and install "
              "scikit-learn)")
        return
    from activation_steering.config import GlobalConfig
    GlobalConfig.set_verbose(False)     # its console logging, on by default

    path = Path(args.extract_dataset)
    if not path.is_file():
        print(f"\n(ibm: skipped: no dataset at {path}; pass --extract-dataset)")
        return
    pairs = parse_pairs(json.loads(path.read_text()), str(path))
    if args.extract_inputs:
        pairs = pairs[:args.extract_inputs]
    expanded = expand_pairs(pairs, "all")
    for form in (["raw", "chat"] if args.extract_text == "both" else [args.extract_text]):
        bench_ibm_form(engine, args, ibm, path, pairs, expanded, form)


def chat_pieces(tokenizer, input_text: str, continuation: str):
    """The text IBM's SteeringDataset makes by default (use_chat_template=True): the pair's
    text as one user turn of the chat template. Split where the continuation starts, so
    the template's opening and the input are the prefix, the rest (continuation, end of
    turn) the continuation."""
    from services.llm_steer.extraction import PieceIds, joiner

    text = input_text + joiner(input_text, continuation)
    framed = tokenizer.apply_chat_template([{"role": "user", "content": text}], tokenize=False,
                                           add_generation_prompt=False)
    cut = framed.index(text) + len(input_text)
    first = tokenizer(framed[:cut], add_special_tokens=False)["input_ids"]
    rest = tokenizer(framed[cut:], add_special_tokens=False)["input_ids"]
    return PieceIds(tuple(first), tuple(rest))


def bench_ibm_form(engine, args, ibm, path, pairs, expanded, form: str) -> None:
    import copy

    from services.llm_steer.extraction import extract_hidden, joiner, tokenize_pair
    from services.llm_steer.vectors import fit_directions

    lm = engine.lm
    # IBM's dataset gets the very strings our texts are made of: input, the joiner's
    # space, continuation; no suffixes; "chat": both sides in the chat template, as
    # IBM's SteeringDataset does by default (and the paper's runs did).
    examples = [(p.input + joiner(p.input, p.compliant), p.input + joiner(p.input, p.non_compliant))
                for p in expanded]
    ibm_tokenizer = copy.deepcopy(lm.tokenizer)   # IBM sets pad_token_id = 0 on it
    piece = (lambda i, c: chat_pieces(lm.tokenizer, i, c)) if form == "chat" else (
        lambda i, c: tokenize_pair(lm.tokenizer, i, c))
    texts = [piece(p.input, c) for p in expanded for c in (p.compliant, p.non_compliant)]
    whole_tokens = sum(len(t.ids) for t in texts)
    shared_tokens = (sum(len(t.continuation_ids) for t in texts)
                     + sum(len(i) for i in {t.input_ids for t in texts}))
    def dataset():
        return ibm.SteeringDataset(ibm_tokenizer, examples, disable_suffixes=True,
                                   use_chat_template=form == "chat")

    ibm_strings = [s for pair in dataset().formatted_dataset for s in (pair.positive, pair.negative)]
    ibm_tokens = sum(len(ibm_tokenizer(s)["input_ids"]) for s in ibm_strings)

    def run_ibm():
        ibm.SteeringVector.train(lm.model, ibm_tokenizer, dataset(), method="pca_pairwise",
                                 accumulate_last_x_tokens=1, batch_size=args.ibm_batch)

    def run_ours(share: bool):
        # train_vector's work on these texts: hidden states at the last token, then the fit
        def fn():
            hidden = extract_hidden(lm, texts, position="last",
                                    batch_size=engine.settings.extraction_batch_size,
                                    share_prefix=share)
            fit_directions(hidden[0::2], hidden[1::2], "pca")
        return fn

    sides = {"ibm": run_ibm, "whole": run_ours(False), "shared": run_ours(True)}
    if args.extract_skip_whole:
        del sides["whole"]
    times: dict[str, list[float]] = {k: [] for k in sides}
    for _ in range(args.extract_repeats):
        for name, fn in sides.items():
            times[name] += median_time(fn, 1)
    n = len(expanded)
    rate = {k: n / statistics.median(v) for k, v in times.items()}
    print(f"\n{form} text ({'chat template, one user turn' if form == 'chat' else 'no template'}"
          f"), N x N pairing of {path.name}: {len(pairs)} inputs, {n} pairs = {2 * n} texts; "
          f"median of {args.extract_repeats} alternating repeats; last token, all "
          f"{lm.num_layers} layers")
    print("\n| extraction side | tokens run | pairs/s | ratio to IBM |")
    print("|---|---|---|---|")
    print(f"| IBM activation-steering (batch {args.ibm_batch}) | {ibm_tokens} | "
          f"{rate['ibm']:.1f} | 1 |")
    if "whole" in rate:
        print(f"| project, every text whole (batch {engine.settings.extraction_batch_size}) | "
              f"{whole_tokens} | {rate['whole']:.1f} | {rate['whole'] / rate['ibm']:.2f} |")
    print(f"| **project, each prefix once (the default)** | {shared_tokens} | "
          f"{rate['shared']:.1f} | **{rate['shared'] / rate['ibm']:.2f}** |")
    print("\nseconds per side: " + ", ".join(
        f"{k} {' '.join(f'{t:.1f}' for t in v)}" for k, v in times.items()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tokens", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--alpha", type=float, default=1.5)
    ap.add_argument("--equiv-tokens", type=int, default=48)
    ap.add_argument("--equiv-modes", default="steps,pass,prefill",
                    help="equivalence: steps (int4 one token a pass), pass (the path in one "
                         "pass), prefill (the prompt through the fast decoder, then one pass)")
    ap.add_argument("--sections", default=",".join(SECTIONS))
    ap.add_argument("--ibm-path", default=os.environ.get("STEERPOSER_BENCH_IBM_PATH"),
                    help="folder holding IBM's activation_steering package (ibm section)")
    ap.add_argument("--ibm-batch", type=int, default=32, help="IBM's batch size (its default)")
    ap.add_argument("--extract-dataset", default=str(PAPER_DATASET))
    ap.add_argument("--extract-inputs", type=int, default=0,
                    help="first K inputs of the dataset, K x K pairs (0: all)")
    ap.add_argument("--extract-repeats", type=int, default=3)
    ap.add_argument("--extract-text", choices=["raw", "chat", "both"], default="both",
                    help="ibm: the pair texts as they are, in the chat template, or both")
    ap.add_argument("--extract-skip-whole", action="store_true",
                    help="ibm: leave out the project's whole-text side")
    ap.add_argument("--quick-float", action="store_true",
                    help="skip the float32 decoder with lookup on (the slowest rows)")
    args = ap.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        ap.error(f"unknown sections {bad}; choose from {SECTIONS}")
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.settings import LlmSteerSettings

    engine = SteerEngine(settings=LlmSteerSettings(threads=args.threads))
    if "healthiness" not in engine.vectors:
        engine.train_builtin(["healthiness"])
    print(f"model {engine.lm.model_id}, torch threads {__import__('torch').get_num_threads()}, "
          f"steering layers {engine.layers[0]}-{engine.layers[-1]}, fast decoder: "
          f"{'on' if engine.fast is not None else 'off (' + engine.fast_reason + ')'}")
    for name in sections:
        t0 = time.perf_counter()
        {"decode": bench_decode, "equivalence": bench_equivalence, "cache": bench_cache,
         "extract": bench_extract, "ibm": bench_ibm}[name](engine, args)
        print(f"\n({name}: {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
