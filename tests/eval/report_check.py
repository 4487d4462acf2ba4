"""Reads the numbers back out of a report.md and recomputes them from runs.parquet.

Independent of steerposer.eval.metrics on purpose: the recomputation is a few plain
loops over the Parquet rows, so a bug in the metrics or the report shows as a mismatch.
"""
from __future__ import annotations

import re
from collections import Counter

import pyarrow.parquet as pq

CONDITIONS = {"SteerPoser (learned alpha)": "steered", "unsteered (our VoxPoser)": "unsteered",
              "prompt-only baseline": "prompt_only"}


def table_after(md: str, heading: str, columns: tuple[str, ...] = ()) -> list[dict]:
    """The first Markdown table after the line starting with ``heading`` whose header
    begins with ``columns``."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading))
    for i in range(start + 1, len(lines)):
        if lines[i].startswith("| ") and lines[i + 1].startswith("|---"):
            header = [c.strip() for c in lines[i].strip("|").split("|")]
            if tuple(header[:len(columns)]) == columns:
                break
    else:
        raise AssertionError(f"no table {columns} after {heading!r}")
    out = []
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        out.append(dict(zip(header, cells)))
    return out


def kn(cell: str) -> tuple[int, int] | None:
    m = re.match(r"(\d+)/(\d+)", cell)
    return (int(m.group(1)), int(m.group(2))) if m else None


def alpha_of(cell: str) -> float:
    return float(cell)


def read_rows(path) -> list[dict]:
    return pq.read_table(path).to_pylist()


def check(md: str, rows: list[dict]) -> list[str]:
    """Every disagreement between the report and the rows (empty: they agree)."""
    problems: list[str] = []
    objects = ["apple", "granola", "pasta", "chocolate"]
    sweep = [r for r in rows if r["experiment"] == "sweep"]
    if sweep:
        table = table_after(md, "## 1. Success vs compliance")
        alphas = sorted({r["requested_alpha"] for r in sweep})
        if [alpha_of(t["alpha"]) for t in table] != alphas:
            problems.append(f"sweep alphas {[t['alpha'] for t in table]} != {alphas}")
        for t in table:
            a = alpha_of(t["alpha"])
            rs = [r for r in sweep if r["requested_alpha"] == a]
            target = rs[0]["target"]
            want = {
                "runs": len(rs),
                "success": (sum(r["success"] for r in rs), len(rs)),
                "compliance": None if target is None else
                (sum(r["success"] and r["grasped_object"] == target for r in rs), len(rs)),
                "chose target": None if target is None else
                (sum(r["chosen_object"] == target for r in rs), len(rs)),
            }
            if int(t["runs"]) != want["runs"]:
                problems.append(f"alpha {a}: runs {t['runs']} != {want['runs']}")
            for col in ("success", "compliance", "chose target"):
                if kn(t[col]) != want[col]:
                    problems.append(f"alpha {a}: {col} {t[col]!r} != {want[col]}")
            chosen = Counter(r["chosen_object"] for r in rs)
            col = next(c for c in t if c.startswith("chose ") and "/" in c)
            if [int(x) for x in t[col].split(" / ")] != [chosen.get(o, 0) for o in objects]:
                problems.append(f"alpha {a}: chosen {t[col]} != {[chosen.get(o, 0) for o in objects]}")
        fails = table_after(md, "### sweep, per alpha")
        for t in fails:
            if t["alpha"] == "**all**":
                continue
            a = alpha_of(t["alpha"])
            rs = [r for r in sweep if r["requested_alpha"] == a]
            failed = sum(1 for r in rs if not r["success"] or
                         (r["target"] is not None and r["grasped_object"] != r["target"]))
            if int(t["failed"]) != failed:
                problems.append(f"alpha {a}: failed {t['failed']} != {failed}")
            classes = Counter(r["failure_class"] for r in rs if r["failure_class"])
            shown = sum(int(v) for k, v in t.items() if k not in ("alpha", "runs", "failed") and v)
            if shown != sum(classes.values()) or shown != failed:
                problems.append(f"alpha {a}: {shown} classified != {failed} failed")
    users = [r for r in rows if r["experiment"] == "users"]
    if users:
        for t in table_after(md, "## 3. Users", ("user", "condition")):
            user = t["user"].split(" ")[0]
            cond = CONDITIONS[t["condition"]]
            rs = [r for r in users if r["user_id"] == user and r["condition"] == cond]
            ex = (sum(r["success"] for r in rs), len(rs))
            al = (sum(r["success"] and r["grasped_object"] == r["target"] for r in rs), len(rs))
            if kn(t["execution"]) != ex:
                problems.append(f"{user}/{cond}: execution {t['execution']} != {ex}")
            if kn(t["alignment"]) != al:
                problems.append(f"{user}/{cond}: alignment {t['alignment']} != {al}")
    return problems
