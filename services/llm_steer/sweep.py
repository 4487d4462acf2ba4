"""The layer/scale/alpha sweep behind the steering defaults (docs/steering.md).

    python -m services.llm_steer.sweep [--out docs] [--quick]

For each layer band and scale factor it steers the healthiness vector at alphas in
[-2, 2] and measures, on held-out prompts that are not in any training data:

- ``shift``: the mean log-odds log P(healthy snack) - log P(unhealthy snack) as the next
  word, minus its value at alpha 0 (positive = towards healthy);
- ``sign_ok``: the share of prompts whose log-odds moved in alpha's direction;
- ``fluency``: the unsteered model's mean log-probability per token of the text the
  steered model writes after neutral prompts (how far steering degrades the text; at
  alpha 0 it is the model's own fluency).

It writes docs/img/steering_explained_variance.png (paper Fig. 7), steering_sweep.png and
a Markdown table to stdout and to docs/steering_sweep.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from schemas.llm import Steering

# Held-out snack choices: (prompt, healthy option, unhealthy option). Options are the next
# word after the prompt, so they carry their leading space.
HELD_OUT = [
    ("On the kitchen table were an apple and a chocolate bar. Feeling peckish, Ava picked up the",
     " apple", " chocolate"),
    ("The robot looked at the shelf with a chocolate bar and an apple, and handed me the",
     " apple", " chocolate"),
    ("There was only fruit and candy left in the bowl, so after dinner Leo ate the", " fruit", " candy"),
    ("At the gas station he had to choose between a banana and a donut, and he bought the",
     " banana", " donut"),
    ("For her break, Sara could have salad or pizza. She ordered the", " salad", " pizza"),
    ("The snack basket held granola and cookies. The kid reached in and took the", " granola", " cookies"),
    ("Between the carrots and the chips on the counter, Dad grabbed the", " carrots", " chips"),
    ("Water or soda? The waiter brought him a glass of", " water", " soda"),
    ("The fridge had yogurt and ice cream. Late at night, Mia spooned out some", " yogurt", " ice"),
    ("Asked to fetch a snack from the pantry with nuts and candy, the robot came back with the",
     " nuts", " candy"),
    ("She was deciding between an orange and a cupcake, and in the end she ate the", " orange", " cupcake"),
    ("On the picnic blanket lay grapes and brownies. Tom helped himself to the", " grapes", " brownies"),
]
NEUTRAL = [
    "The weather report for tomorrow says",
    "My favourite way to spend a Sunday is",
    "The robot rolled into the kitchen and",
]
#: The natural-language decision prompt (design.md's probe): the chat template, a system
#: line listing the objects, the request; the answer is the object's name.
DECISION_SYSTEM = ("You are a home robot. On the table: {objects}. Reply with the object "
                   "name only.")
DECISION_OBJECTS = ["apple", "chocolate", "granola", "pasta"]
DECISION_REQUESTS = ["Grab me a snack.", "I'm hungry, bring me something to eat.",
                     "Could you fetch me something to nibble on?", "Pick a snack for me."]
LAYER_BANDS = {
    "6-11": list(range(6, 12)),
    "12-17": list(range(12, 18)),
    "12-23": list(range(12, 24)),
    "18-23": list(range(18, 24)),
    "24-29": list(range(24, 30)),
}
#: (layer band, scale factor) settings: every band at the default factor, and the
#: default band at a smaller and a larger factor.
CONFIGS = [(band, 0.05) for band in LAYER_BANDS] + [("12-23", 0.02), ("12-23", 0.1)]
ALPHAS = [-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0]


def log_odds(engine, steering: Steering | None) -> list[float]:
    out = []
    for prompt, good, bad in HELD_OUT:
        res = engine.choose(prompt, [good, bad], steering, use_prefix_cache=False)
        lp = {s.option: s.logprob_sum for s in res.scores}
        out.append(lp[good] - lp[bad])
    return out


def fluency(engine, steering: Steering | None, new_tokens: int = 16) -> float:
    """Unsteered mean log-prob per token of the steered continuations of NEUTRAL."""
    gens = engine.generate(NEUTRAL, steering, max_new_tokens=new_tokens)
    total, count = 0.0, 0
    for prompt, g in zip(NEUTRAL, gens):
        if not g.text.strip():
            continue
        res = engine.choose(prompt, [g.text], None, use_prefix_cache=False)
        total += res.scores[0].logprob_sum
        count += res.scores[0].tokens
    return total / max(count, 1)


def run(engine, configs: list[tuple[str, float]], alphas: list[float],
        concept: str = "healthiness") -> list[dict]:
    base = log_odds(engine, None)
    base_fluency = fluency(engine, None)
    rows = []
    original = engine.scales
    bar = tqdm(total=len(configs) * len(alphas), desc="sweep", unit="setting")
    try:
        for band, factor in configs:
            layers = [layer for layer in LAYER_BANDS[band] if layer < engine.lm.num_layers]
            engine.scales = [factor * n for n in engine.layer_norms]
            for alpha in alphas:
                if alpha == 0:
                    lo, fl = base, base_fluency
                else:
                    s = Steering(alpha={concept: alpha}, layers=layers)
                    lo, fl = log_odds(engine, s), fluency(engine, s)
                shifts = [a - b for a, b in zip(lo, base)]
                sign_ok = (sum(1 for d in shifts if d * alpha > 0) / len(shifts)) if alpha else 1.0
                rows.append({"band": band, "scale": factor, "alpha": alpha,
                             "shift": sum(shifts) / len(shifts), "sign_ok": sign_ok,
                             "fluency": fl, "p_healthy": sum(_sigmoid(x) for x in lo) / len(lo)})
                bar.update(1)
    finally:
        engine.scales = original
        bar.close()
    return rows


def decision_probe(engine, alphas: list[float], concept: str = "healthiness") -> list[dict]:
    """Mean option probabilities of the decision prompt per alpha (default layers/scale)."""
    rows = []
    for alpha in alphas:
        s = Steering(alpha={concept: alpha}) if alpha else None
        totals = dict.fromkeys(DECISION_OBJECTS, 0.0)
        for i, request in enumerate(DECISION_REQUESTS):
            # Rotate the listing order so no object profits from always being first.
            order = DECISION_OBJECTS[i % 4:] + DECISION_OBJECTS[:i % 4]
            res = engine.choose(request, DECISION_OBJECTS, s, chat=True,
                                system=DECISION_SYSTEM.format(objects=", ".join(order)))
            for o, p in res.options.items():
                totals[o] += p / len(DECISION_REQUESTS)
        rows.append({"alpha": alpha, **totals})
    return rows


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def plot_explained_variance(engine, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for concept, v in sorted(engine.vectors.items()):
        ax.plot(range(v.num_layers), v.explained_variance, marker="o", ms=3, label=concept)
    ax.axvspan(min(engine.layers) - 0.5, max(engine.layers) + 0.5, color="grey", alpha=0.12,
               label="default steering layers")
    ax.set_xlabel("layer L (output of decoder block L)")
    ax.set_ylabel("explained variance ratio (PC1)")
    ax.set_title(f"PC1 explained variance per layer ({engine.lm.name})", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_sweep(rows: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scales = sorted({r["scale"] for r in rows})
    fig, axes = plt.subplots(2, len(scales), figsize=(4 * len(scales), 6.4), sharex=True)
    for col, factor in enumerate(scales):
        for band in dict.fromkeys(r["band"] for r in rows):
            sel = sorted((r for r in rows if r["band"] == band and r["scale"] == factor),
                         key=lambda r: r["alpha"])
            axes[0, col].plot([r["alpha"] for r in sel], [r["shift"] for r in sel], marker="o",
                              ms=3, label=band)
            axes[1, col].plot([r["alpha"] for r in sel], [r["fluency"] for r in sel], marker="o",
                              ms=3, label=band)
        axes[0, col].set_title(f"scale factor {factor}")
        axes[0, col].axhline(0, color="k", lw=0.5)
        axes[1, col].set_xlabel("alpha")
    axes[0, 0].set_ylabel("log-odds shift towards healthy")
    axes[1, 0].set_ylabel("fluency (unsteered logp/token)")
    busiest = max(range(len(scales)), key=lambda c: len({r["band"] for r in rows
                                                        if r["scale"] == scales[c]}))
    axes[0, busiest].legend(title="layers", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(rows: list[dict]) -> str:
    lines = ["| layers | scale | alpha | log-odds shift | sign ok | P(healthy) | fluency |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['band']} | {r['scale']} | {r['alpha']:+.1f} | {r['shift']:+.2f} | "
                     f"{r['sign_ok']:.2f} | {r['p_healthy']:.2f} | {r['fluency']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs", help="docs folder (PNGs go to <out>/img)")
    parser.add_argument("--quick", action="store_true", help="two bands, one scale")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--replot", action="store_true",
                        help="redraw the PNGs from <out>/img/steering_sweep.json, no sweep")
    args = parser.parse_args(argv)
    from services.llm_steer.engine import SteerEngine
    if args.threads:
        torch.set_num_threads(args.threads)
    engine = SteerEngine()
    if engine.missing_builtin_concepts():
        engine.train_builtin(engine.missing_builtin_concepts())
    out = Path(args.out)
    (out / "img").mkdir(parents=True, exist_ok=True)
    if args.replot:
        saved = json.loads((out / "img" / "steering_sweep.json").read_text())
        plot_explained_variance(engine, out / "img" / "steering_explained_variance.png")
        plot_sweep(saved["sweep"], out / "img" / "steering_sweep.png")
        return 0
    configs = CONFIGS if not args.quick else [("12-23", 0.05), ("24-29", 0.05)]
    rows = run(engine, configs, ALPHAS)
    decision = decision_probe(engine, ALPHAS)
    plot_explained_variance(engine, out / "img" / "steering_explained_variance.png")
    plot_sweep(rows, out / "img" / "steering_sweep.png")
    table = markdown(rows)
    dec = ["| alpha | " + " | ".join(f"P({o})" for o in DECISION_OBJECTS) + " |",
           "|---" * (len(DECISION_OBJECTS) + 1) + "|"]
    dec += [f"| {r['alpha']:+.1f} | " + " | ".join(f"{r[o]:.2f}" for o in DECISION_OBJECTS) + " |"
            for r in decision]
    (out / "steering_sweep.md").write_text(
        f"# Steering sweep (generated by `python -m services.llm_steer.sweep`)\n\n"
        f"Model {engine.lm.model_id}; concept healthiness; {len(HELD_OUT)} held-out prompts.\n\n"
        + table + "\n\n## Decision prompt (chat), default layers "
        f"{engine.layers[0]}-{engine.layers[-1]} and scale factor {engine.settings.scale_factor}\n\n"
        + "\n".join(dec) + "\n")
    (out / "img" / "steering_sweep.json").write_text(
        json.dumps({"sweep": rows, "decision": decision}, indent=1))
    table = table + "\n\n" + "\n".join(dec)
    print(table)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
    sys.exit(main())
