"""A user whose history covers two concepts: the alpha per concept with and without tags.

    python bench/probe_concept_users.py [--user datasets/users/nora.json]

Trains the built-in healthiness and eco vectors into a temporary data dir, projects every
text of the user's file on both (one forward pass per batch), and computes the
calibrator's text alpha (services/calibrator/state.py) for: the file as it is (each pair
naming its concept), the same pairs without their tags (every rating counts for every
concept, the behaviour before), and each concept's pairs alone. Results:
docs/steering.md, "Users with several concepts".
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from schemas.events import ProjectionsComputed  # noqa: E402
from schemas.llm import ProjectItem  # noqa: E402
from services.calibrator.state import CalibratorState  # noqa: E402
from services.llm_steer.engine import SteerEngine  # noqa: E402
from services.llm_steer.settings import LlmSteerSettings  # noqa: E402
from spine.settings import CommonSettings  # noqa: E402
from steerposer.rated_pairs import import_events, load_rated_pairs  # noqa: E402

CONCEPTS = ("healthiness", "eco")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--user", default=str(REPO / "datasets" / "users" / "nora.json"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pairs = load_rated_pairs(Path(args.user))
    cache = REPO / "data" / "models"
    with tempfile.TemporaryDirectory() as tmp:
        eng = SteerEngine(LlmSteerSettings(model_cache_dir=str(cache)),
                          CommonSettings(data_dir=Path(tmp)))
        eng.train_builtin(list(CONCEPTS), progress=False)
        texts = sorted({(p["input"], c) for p in pairs
                        for c in (p["compliant_continuation"], p["non_compliant_continuation"])})
        projected = dict(zip(texts, eng.project(
            [ProjectItem(query=q, continuation=c) for q, c in texts], list(CONCEPTS)), strict=True))
        state = CalibratorState()
        for c in CONCEPTS:
            v = eng.vectors[c]
            state.update_vector(c, v.vector_id, v.num_layers, eng.layers)
        untag = [{k: v for k, v in p.items() if k != "concept"} for p in pairs]
        users = {"tagged": pairs, "untagged": untag}
        users.update({f"{c} pairs alone": [p for p in pairs if p.get("concept") == c]
                      for c in CONCEPTS})
        for user, items in users.items():
            for ev in import_events(user.replace(" ", "_"), items):
                state.apply(ev)
                for cp in projected[(ev.query, ev.continuation)].projections:
                    state.apply(ProjectionsComputed.from_layers(
                        cp.layers, source="calibrator", user_id=ev.user_id,
                        rating_event_id=ev.event_id, concept=cp.concept, vector_id=cp.vector_id))
    print(f"{Path(args.user).name}: {len(pairs)} pairs; steering layers "
          f"{min(eng.layers)}-{max(eng.layers)}")
    print("| history | concept | ratings | relevant (d) | level | paper's alpha |")
    print("|---|---|---|---|---|---|")
    for user in users:
        for c in CONCEPTS:
            if user.endswith("alone") and not user.startswith(c):
                continue
            r = state.alpha(user.replace(" ", "_"), c)
            assert r is not None
            level = "" if r.level is None else f"{r.level:.2f}"
            print(f"| {user} | {c} | {r.n_ratings} | {'yes' if r.relevant else 'no'} "
                  f"({r.separation:+.2f}) | {level} | {r.alpha:+.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
