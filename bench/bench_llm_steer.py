"""llm_steer benchmarks on the default model; prints ratios and a Markdown table.

    nice -n 10 .venv/bin/python bench/bench_llm_steer.py [--repeats 5]

1. steered vs unsteered decoding throughput (tokens/s), batch 1, greedy; the steered run
   adds the healthiness vector at every default steering layer. Target ratio >= 0.97.
2. warm vs cold LMP call with the prefix cache: a long fixed few-shot prefix (the shape of
   a VoxPoser LMP prompt, ~2.7k tokens) + a short query; a generate call with 24 new
   tokens, and a choose call over 4 options. Target warm/cold <= 0.2.
3. extraction throughput: contrastive pairs per second when training a vector.

Runs are interleaved (A, B, A, B, ...) and medians reported, so that load from other
processes on the machine hits both sides alike.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")

from schemas.llm import Steering  # noqa: E402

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tokens", type=int, default=64)
    args = ap.parse_args(argv)
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.vectors import load_dataset

    engine = SteerEngine()
    if "healthiness" not in engine.vectors:
        engine.train_builtin(["healthiness"])
    steer = Steering(alpha={"healthiness": 1.0})
    prompt = ["The robot rolled into the kitchen, looked at the table and"]
    engine.generate(prompt, None, max_new_tokens=4)            # warm-up

    # 1. steered vs unsteered decoding
    plain_tps, steered_tps = [], []
    for _ in range(args.repeats):
        for sink, s in ((plain_tps, None), (steered_tps, steer)):
            t0 = time.perf_counter()
            g = engine.generate(prompt, s, max_new_tokens=args.tokens, stop=[])[0]
            # Count generated tokens; a row that hit EOS early still ran its steps.
            sink.append(max(g.new_tokens, 1) / (time.perf_counter() - t0))
    decode_ratio = statistics.median(steered_tps) / statistics.median(plain_tps)

    # 2. prefix cache: cold (no cache) vs warm LMP call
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
    # The same prefix for a choose call (the decision LMP's primitive): no decoding, so the
    # warm call pays only for the query and the options.
    options = [" apple", " chocolate", " granola", " pasta"]
    choose_kw = dict(prefix=prefix)
    engine.choose(query, options, steer, **choose_kw)
    cold_c, warm_c = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        r_cold = engine.choose(query, options, steer, use_prefix_cache=False, **choose_kw)
        cold_c.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        r_warm = engine.choose(query, options, steer, **choose_kw)
        warm_c.append(time.perf_counter() - t0)
    assert all(abs(r_cold.options[o] - r_warm.options[o]) < 1e-4 for o in options)
    choose_ratio = statistics.median(warm_c) / statistics.median(cold_c)

    # 3. extraction throughput
    pairs, digest = load_dataset(Path(__file__).resolve().parents[1] / "datasets/concepts/healthiness.json")
    times = median_time(lambda: engine.train("bench_tmp", pairs, dataset_hash=digest),
                        max(1, args.repeats // 2))
    (engine.vectors_dir / "bench_tmp.safetensors").unlink(missing_ok=True)
    (engine.vectors_dir / "bench_tmp.json").unlink(missing_ok=True)
    engine.vectors.pop("bench_tmp", None)
    pairs_per_s = len(pairs) / statistics.median(times)

    print(f"model {engine.lm.model_id}, torch threads {__import__('torch').get_num_threads()}, "
          f"steering layers {engine.layers[0]}-{engine.layers[-1]}")
    print("| measure | value | target |")
    print("|---|---|---|")
    print(f"| unsteered decoding, tokens/s (median of {args.repeats}) | "
          f"{statistics.median(plain_tps):.1f} | |")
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
    print(f"| extraction, contrastive pairs/s ({len(pairs)} pairs, 2 texts each) | {pairs_per_s:.1f} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
