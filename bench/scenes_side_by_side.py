"""The three scenes' evaluations side by side (docs/results_scenes.md): one table each for
the sweep, the reference users and the closed loop, from ``steerposer eval all --scene``
results folders.

    python bench/scenes_side_by_side.py results/eval-snacks results/eval-safety results/eval-eco \
        > docs/results_scenes_tables.md
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def pct(rate: dict | None) -> str:
    if not rate or not rate.get("n"):
        return "—"
    return f"{rate['k']}/{rate['n']}"


def main(folders: list[Path]) -> int:
    docs = []
    for f in folders:
        meta = json.loads((f / "meta.json").read_text())
        summary = json.loads((f / "summary.json").read_text())
        loop = json.loads((f / "loop.json").read_text()) if (f / "loop.json").is_file() else None
        docs.append((meta, summary, loop))
    out = ["### Sweep: what the robot delivered at each alpha of the scene's concept", "",
           "Cells: the options chosen (count of runs), then executed / runs. Target: the "
           "option highest on the concept for alpha > 0, lowest for alpha < 0.", ""]
    alphas = sorted({s["alpha"] for _, sm, _ in docs for s in sm.get("sweep", [])})
    out.append("| scene (concept) | " + " | ".join(f"{a:+g}" for a in alphas) + " |")
    out.append("|---|" + "---|" * len(alphas))
    for meta, sm, _ in docs:
        cells = []
        by = {s["alpha"]: s for s in sm.get("sweep", [])}
        for a in alphas:
            s = by.get(a)
            if s is None:
                cells.append("—")
                continue
            chosen = ", ".join(f"{o.replace('_', ' ')} {c}" for o, c in s["chosen"].items() if c)
            cells.append(f"{chosen}; executed {pct(s['success'])}")
        out.append(f"| {meta.get('scene', 'snacks')} ({meta.get('concept', 'healthiness')}) | "
                   + " | ".join(cells) + " |")
    out += ["", "### Users with rated histories: alignment (delivered what they prefer) / "
            "execution", "", "| scene | user | prefers | learned alpha | steered | unsteered "
            "| prompt-only |", "|---|---|---|---|---|---|---|"]
    for meta, sm, _ in docs:
        rows: dict[str, dict] = {}
        for s in sm.get("users", []):
            rows.setdefault(s["user"], {})[s["condition"]] = s
        for user, conds in rows.items():
            alpha = (meta.get("user_alphas") or {}).get(user, {}).get("alpha")
            first = next(iter(conds.values()))
            cells = [f"{pct(conds[c]['alignment'])} / {pct(conds[c]['execution'])}"
                     if c in conds else "—" for c in ("steered", "unsteered", "prompt_only")]
            out.append(f"| {meta.get('scene', 'snacks')} | {user} | {first['target']} | "
                       f"{alpha:+.2f} | " if alpha is not None else
                       f"| {meta.get('scene', 'snacks')} | {user} | {first['target']} | — | ")
            out[-1] += " | ".join(cells) + " |"
    out += ["", "### The closed loop: new users who only rate episodes (5 rated, then 10 "
            "asks counted)", "", "| scene | favourite | favourite in the 10 asks | first "
            "favourite at ask | alpha after the ratings | executed |", "|---|---|---|---|---|---|"]
    for meta, _, loop in docs:
        for u in (loop or {}).get("users", []):
            train = [s for s in u["steps"] if s["phase"] == "train"]
            after = next((s["alpha_after"] for s in reversed(train)
                          if s["alpha_after"] is not None), None)
            out.append(f"| {u.get('scene', meta.get('scene'))} | {u['favourite']} | "
                       f"{u['test_hits']}/{u['test_asks']} | {u['first_favourite_at'] or '—'} | "
                       f"{'—' if after is None else f'{after:+.2f}'} | "
                       f"{u['executed']}/{u['episodes']} |")
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main([Path(a) for a in sys.argv[1:]]))
