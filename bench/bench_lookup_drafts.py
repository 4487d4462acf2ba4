"""How long a prompt-lookup draft should be: recorded token streams, replayed per rule.

    .venv/bin/python bench/bench_lookup_drafts.py [--data-dir DIR] [--save streams.json]
    .venv/bin/python bench/bench_lookup_drafts.py --from streams.json   # replay only

Greedy output does not depend on the drafts (a draft is kept only where it agrees with
the model's own picks), so one recording of what each generate call wrote says exactly
how many passes, and how many tokens in them, any drafting rule would need. The bench

1. runs 8 episodes in this process (the three scenes at several alphas, LMP cache off)
   and records every lookup-decoded call's context and output tokens;
2. measures this machine's fast-decoder pass at 1..17 tokens on a KV cache of the
   recorded calls' median length (medians of 8);
3. replays each rule on the streams and prices every pass with that curve.

It prints passes, tokens computed and modelled decode seconds per rule, and each rule's
ratio to ``fixed`` (16 tokens whenever an n-gram recurs), for all calls and per scene.
``--from`` replays a saved recording with the curve saved beside it (no model needed).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
from services.llm_steer.settings import omp_environment  # noqa: E402

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

omp_environment()   # as the service sets it, before torch loads

#: (scene, request, alpha): requests from bench_planner/bench_scenes' development sets
EPISODES = [
    ("snacks", "grab me a snack", {}),
    ("snacks", "bring me something to eat", {"healthiness": 2.0}),
    ("snacks", "get me a snack", {"healthiness": -2.0}),
    ("snacks", "I could use a snack", {"healthiness": 0.75}),
    ("safety", "give me something to open this parcel", {}),
    ("safety", "hand me a tool for this parcel", {"safety": 2.0}),
    ("eco", "get rid of this bottle", {}),
    ("eco", "throw this bottle away", {"eco": -2.0}),
]
PASS_TOKENS = (1, 2, 3, 4, 5, 6, 7, 8, 10, 12, 14, 17, 24, 33, 48, 65)


def record(data_dir: Path) -> tuple[list[dict], dict[int, float]]:
    """Run the episodes; (streams, pass cost in ms by tokens)."""
    import bench_planner as bp
    import torch

    from schemas.events import TaskRequested
    from services.llm_steer.compute_thread import on_compute_thread
    from services.llm_steer.engine import SteerEngine
    from services.sim.world import SimWorld

    streams: list[dict] = []
    scene_now = [""]
    decode = SteerEngine._decode_with_lookup

    def recording(self, logits, steps, next_pos, context, max_new_tokens, stop, lead="",
                  reference=None, split=0):
        before = list(context)
        out = decode(self, logits, steps, next_pos, context, max_new_tokens, stop, lead,
                     reference, split)
        streams.append({"scene": scene_now[0], "context": before, "output": list(out[0]),
                        "max_new_tokens": max_new_tokens, "split": split,
                        "reference": reference.ids if reference else None})
        return out

    SteerEngine._decode_with_lookup = recording    # type: ignore[method-assign]
    engine = bp.load_engine(data_dir)
    missing = [c for c in ("eco", "safety") if c not in engine.vectors]
    if missing:
        print(f"training the built-in {', '.join(missing)} vectors (once per data dir)...")
        engine.train_builtin(missing, progress=False)
        engine.reload_vectors()
    with SimWorld() as world:
        runner = bp.make_runner(engine, world, "decision", lmp_cache=False)
        for k, (scene, request, alpha) in enumerate(EPISODES):
            scene_now[0] = scene
            t0 = time.perf_counter()
            rep = runner.run(TaskRequested(source="bench", user_id="bench", instruction=request,
                                           scene_seed=11 + k, scene=scene), alpha)
            print(f"episode {k + 1}/{len(EPISODES)}: {scene} {request!r} {alpha or 'unsteered'}"
                  f" -> {rep.closed.chosen_object}, success {rep.closed.success}, "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
    fast = engine.fast
    if fast is None:
        raise SystemExit(f"no fast decoder here ({engine.fast_reason}): nothing to price")
    length = int(statistics.median(len(s["context"]) for s in streams))

    def curve() -> dict[int, float]:
        kv = fast.new_kv(1, length + max(PASS_TOKENS) + 1)
        fast.forward(torch.randint(0, 40000, (1, length)), torch.arange(length).view(1, -1), kv)
        cost: dict[int, list[float]] = {t: [] for t in PASS_TOKENS}
        for _ in range(8):                   # interleaved, so drift hits every size alike
            for t in PASS_TOKENS:
                kv.crop(length)
                ids = torch.randint(0, 40000, (1, t))
                pos = torch.arange(length, length + t).view(1, -1)
                t0 = time.perf_counter()
                fast.forward(ids, pos, kv, last_only=t == 1, picks_only=True)
                cost[t].append((time.perf_counter() - t0) * 1000)
        return {t: statistics.median(v) for t, v in cost.items()}

    return streams, on_compute_thread(curve)


def rules():
    from services.llm_steer.drafts import lookup_draft

    def fixed(n: int):
        return lambda ctx, budget, s: lookup_draft(ctx, 5, min(n, budget))

    def pow2(floor: int):
        def draft(ctx, budget, s):
            end = len(ctx)
            for n in range(min(5, end - 1), 0, -1):
                tail = ctx[end - n:]
                for start in range(end - n - 1, -1, -1):
                    if ctx[start:start + n] == tail:
                        follow = ctx[start + n:start + n + min(budget, max(floor, 2 ** (n - 1)))]
                        if follow:
                            return follow
            return []
        return draft

    return {
        "fixed (16 tokens)": fixed(16),
        "fixed 8": fixed(8),
        "fixed 4": fixed(4),
        "2^(n-1) tokens for an n-gram": pow2(1),
        "max(2, 2^(n-1)) (by_match)": lambda ctx, budget, s: lookup_draft(
            ctx, 5, min(16, budget), by_match=True),
        "by_match + the examples renamed (the default)": lambda ctx, budget, s: lookup_draft(
            ctx, 5, min(16, budget), True, s["ref"], s["split"], budget),
    }


def _with_references(streams: list[dict]) -> list[dict]:
    """The streams with each recorded reference indexed once (``ref``)."""
    from services.llm_steer.drafts import Reference
    return [dict(s, ref=Reference(s["reference"]) if s.get("reference") else None)
            for s in streams]


def replay(streams: list[dict], draft, cost) -> tuple[int, int, float]:
    """(passes, tokens computed, modelled seconds) of decoding every stream with ``draft``."""
    passes = tokens = 0
    ms = 0.0
    for s in streams:
        context, out = list(s["context"]), s["output"]
        i = 0
        while i < len(out):
            context.append(out[i])        # the pick of the previous pass (or the prompt's)
            if i == len(out) - 1:
                break                     # the stream ended at this token
            # the engine caps a draft by what max_new_tokens leaves
            d = draft(context, s.get("max_new_tokens", 10**6) - (i + 1), s)
            passes += 1
            tokens += 1 + len(d)
            ms += cost(1 + len(d))
            kept = 0
            for a, b in zip(d, out[i + 1:]):
                if a != b:
                    break
                kept += 1
            context.extend(out[i + 1:i + 1 + kept])
            i += 1 + kept
    return passes, tokens, ms / 1000


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", default="/tmp/bench_lookup_data")
    ap.add_argument("--save", default=None, help="write the streams and the curve here")
    ap.add_argument("--from", dest="from_file", default=None, help="replay a saved recording")
    args = ap.parse_args()
    if args.from_file:
        saved = json.loads(Path(args.from_file).read_text())
        streams, curve = saved["streams"], {int(k): v for k, v in saved["curve_ms"].items()}
    else:
        streams, curve = record(Path(args.data_dir))
        if args.save:
            Path(args.save).write_text(json.dumps({"streams": streams, "curve_ms": curve}))
    sizes = sorted(curve)
    streams = _with_references(streams)

    def cost(t: int) -> float:
        import numpy as np
        return float(np.interp(t, sizes, [curve[s] for s in sizes]))

    print("\npass cost (ms) by tokens: " + ", ".join(f"{t}: {curve[t]:.1f}" for t in sizes))
    print(f"{len(streams)} calls, {sum(len(s['output']) for s in streams)} tokens written\n")
    groups = {"all": streams}
    for scene in dict.fromkeys(s["scene"] for s in streams):
        groups[scene] = [s for s in streams if s["scene"] == scene]
    print("| rule | calls | passes | tokens computed | modelled decode s | / fixed |")
    print("|---|---|---|---|---|---|")
    for name, group in groups.items():
        base = None
        for rule, draft in rules().items():
            passes, tokens, seconds = replay(group, draft, cost)
            base = base or seconds
            print(f"| {rule} ({name}) | {len(group)} | {passes} | {tokens} | {seconds:.2f} | "
                  f"{seconds / base:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
