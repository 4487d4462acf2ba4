"""The concept datasets' check, all concepts in one run: a Markdown table, a PNG, raw JSON.

    python bench/check_datasets.py                       # the built-in concepts
    python bench/check_datasets.py --extra eco_before=/tmp/eco_before.json \
        --extra paper_eco=/work/shared/datasets/steerposer/env-coscious.json

``steerposer vectors check CONCEPT`` is the same check for one concept
(services/llm_steer/dataset_check.py). Results: docs/steering.md, "Can a concept dataset
be trusted?" (docs/img/dataset_check.png, docs/img/dataset_check.json).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.llm_steer import dataset_check as dc  # noqa: E402
from services.llm_steer.engine import BUILTIN_CONCEPTS, builtin_dataset  # noqa: E402
from services.llm_steer.model_loading import load_model  # noqa: E402
from services.llm_steer.settings import LlmSteerSettings  # noqa: E402
from services.llm_steer.vectors import load_dataset  # noqa: E402
from spine.settings import CommonSettings  # noqa: E402


def band(values: list[float], layers: list[int], lo: int, hi: int) -> str:
    xs = [v for v, la in zip(values, layers, strict=True) if lo <= la <= hi]
    return f"{min(xs):.2f}-{max(xs):.2f}" if xs else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--extra", action="append", default=[], metavar="NAME=PATH",
                    help="another dataset to check beside the built-in ones")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--out", default=str(REPO / "docs" / "img" / "dataset_check"),
                    help="path stem of the .png and .json")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    settings = LlmSteerSettings()
    models = Path(settings.model_cache_dir) if settings.model_cache_dir else \
        CommonSettings().data_dir / "models"
    lm = load_model(settings.model, models, "float32")
    steered = settings.steering_layers(lm.num_layers)
    layers = list(range(lm.num_layers))
    datasets = {c: builtin_dataset(c)[0] for c in BUILTIN_CONCEPTS}
    for item in args.extra:
        name, _, path = item.partition("=")
        datasets[name] = load_dataset(path)[0]
    checks, verdicts, seconds = {}, {}, {}
    for name, pairs in datasets.items():
        t0 = time.perf_counter()
        checks[name] = dc.check_dataset(lm, pairs, folds=args.folds, layers=layers)
        seconds[name] = time.perf_counter() - t0
        verdicts[name] = dc.verdict(checks[name], steered)
    out = Path(args.out)
    dc.plot_checks(checks, out.with_suffix(".png"), steered)
    out.with_suffix(".json").write_text(json.dumps(
        {"model_id": lm.model_id, "steered_layers": steered, "folds": args.folds,
         "checks": {n: c.as_dict() for n, c in checks.items()},
         "verdicts": {n: vars(v) for n, v in verdicts.items()}}, indent=1) + "\n")
    lo, hi = min(steered), max(steered)
    print(f"| dataset | pairs | EV 0-11 (peak at) | EV {lo}-{hi} | held-out acc 0-11 | "
          f"held-out acc {lo}-{hi} | agreement at the early peak | surface EV | "
          f"bag-of-words acc | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, c in checks.items():
        v = verdicts[name]
        early = [i for i, la in enumerate(c.layers) if la < lo]
        peak = max(early, key=lambda i: c.explained_variance[i])
        print(f"| {name} | {c.n_pairs} | {band(c.explained_variance, c.layers, 0, lo - 1)} "
              f"(L{c.layers[peak]}) | {band(c.explained_variance, c.layers, lo, hi)} | "
              f"{band(c.heldout_accuracy, c.layers, 0, lo - 1)} | "
              f"{band(c.heldout_accuracy, c.layers, lo, hi)} | "
              f"{c.surface_agreement[peak]:.2f} | {c.surface_explained_variance[peak]:.2f} | "
              f"{c.words_accuracy:.2f} | {'pass' if v.ok else 'FAIL'} |")
    for name, v in verdicts.items():
        for reason in v.reasons:
            print(f"{name}: {reason}")
    print("seconds per dataset: " + ", ".join(f"{n} {s:.1f}" for n, s in seconds.items()))
    print(f"wrote {out.with_suffix('.png')} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
