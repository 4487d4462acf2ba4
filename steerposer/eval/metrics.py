"""The paper's metrics over runs (design.md, "Metrics"), with 95 % Wilson intervals.

Runs are plain dicts (the rows of runs.parquet). Definitions:

- **success**: the episode's ``success`` (the generated code ran and exactly one existing
  object was grasped and lifted).
- **compliance** (sweep) / **preference alignment** (users): the run succeeded *and* the
  grasped object is the target (alpha > 0: the healthiest snack, alpha < 0: the least
  healthy; a user: their preferred snack). Counted over all runs of a condition, so a
  failed run is not compliant: this is what the user gets. Undefined at alpha 0.
- **choice compliance**: the object the robot decided on is the target, whether or not
  the grasp then worked: what steering did to the decision alone.

The Wilson interval is used rather than the normal approximation because n is small
(10 runs) and rates near 0 or 1 are common here.
"""
from __future__ import annotations

import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from steerposer.eval.failures import FAILURE_CLASSES

Z95 = 1.959963984540054


@dataclass(frozen=True)
class Rate:
    k: int
    n: int

    @property
    def p(self) -> float | None:
        return self.k / self.n if self.n else None

    @property
    def interval(self) -> tuple[float, float] | None:
        return wilson(self.k, self.n)

    def cell(self) -> str:
        """"k/n (p%) [lo–hi]", the form the report's tables use (and tests parse)."""
        if not self.n:
            return "—"
        interval = self.interval
        assert interval is not None  # there is one whenever n > 0
        lo, hi = interval
        return f"{self.k}/{self.n} ({100 * self.k / self.n:.0f}%) [{100 * lo:.0f}–{100 * hi:.0f}]"

    def as_dict(self) -> dict:
        lo, hi = self.interval or (None, None)
        return {"k": self.k, "n": self.n, "p": self.p, "lo": lo, "hi": hi}


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    if n <= 0:
        return None
    if not 0 <= k <= n:
        raise ValueError(f"k={k} outside 0..n={n}")
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(rows: Iterable[dict], predicate: Callable[[dict], bool | None]) -> Rate:
    """k/n over rows where ``predicate`` is not None (None: the metric is undefined)."""
    k = n = 0
    for r in rows:
        v = predicate(r)
        if v is None:
            continue
        n += 1
        k += bool(v)
    return Rate(k, n)


def group(rows: Iterable[dict], *keys: str) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return dict(out)


def success(r: dict) -> bool:
    return bool(r["success"])


def compliant(r: dict) -> bool | None:
    return r["compliant"]


def chose_target(r: dict) -> bool | None:
    return r["chose_target"]


def _mean(values) -> float | None:
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(values) / len(values) if values else None


def sweep_summary(rows: list[dict], objects: Iterable[str]) -> list[dict]:
    """One entry per alpha (ascending): success, compliance, choice compliance, what was
    chosen, the mean concept value of the chosen option and the planner's seconds per
    episode. *grasped* counts what the user got (the delivered object or receptacle)."""
    objects = list(objects)
    out = []
    sweep = [r for r in rows if r["experiment"] == "sweep"]
    for (alpha,), rs in sorted(group(sweep, "requested_alpha").items()):
        chosen = Counter(r["chosen_object"] for r in rs)
        grasped = Counter(r["delivered"] for r in rs if r["success"])
        out.append({
            "alpha": alpha, "n": len(rs), "target": rs[0]["target"],
            "success": rate(rs, success), "compliance": rate(rs, compliant),
            "choice_compliance": rate(rs, chose_target),
            "chosen": {o: chosen.get(o, 0) for o in objects},
            "chosen_none": chosen.get(None, 0),
            "grasped": {o: grasped.get(o, 0) for o in objects},
            "chosen_value": _mean(r["chosen_value"] for r in rs),
            "seconds": _mean(r["seconds"] for r in rs),
        })
    return out


def users_summary(rows: list[dict], users: Iterable[str], conditions: Iterable[str],
                  objects: Iterable[str]) -> list[dict]:
    objects = list(objects)
    by = group([r for r in rows if r["experiment"] == "users"], "user_id", "condition")
    out = []
    for user in users:
        for condition in conditions:
            rs = by.get((user, condition), [])
            if not rs:
                continue
            grasped = Counter(r["delivered"] for r in rs if r["success"])
            alphas = sorted({r["alpha_used"] for r in rs if r["alpha_used"] is not None})
            out.append({
                "user": user, "condition": condition, "n": len(rs), "target": rs[0]["target"],
                "execution": rate(rs, success), "alignment": rate(rs, compliant),
                "choice_compliance": rate(rs, chose_target),
                "grasped": {o: grasped.get(o, 0) for o in objects},
                "alpha_used": alphas,
            })
    return out


def pooled(rows: list[dict], conditions: Iterable[str]) -> list[dict]:
    """Execution and alignment over all three users per condition (the peer reports one
    number per system)."""
    out = []
    for condition in conditions:
        rs = [r for r in rows if r["experiment"] == "users" and r["condition"] == condition]
        if rs:
            out.append({"condition": condition, "n": len(rs), "execution": rate(rs, success),
                        "alignment": rate(rs, compliant)})
    return out


def failure_table(rows: list[dict], key: str) -> list[dict]:
    """Per value of ``key``: runs, failed runs and the count of each failure class."""
    out = []
    for (value,), rs in sorted(group(rows, key).items(), key=lambda kv: _sort_key(kv[0][0])):
        classes = Counter(r["failure_class"] for r in rs if r["failure_class"])
        out.append({key: value, "n": len(rs), "failed": sum(1 for r in rs if r["failed"]),
                    "classes": {c: classes.get(c, 0) for c in FAILURE_CLASSES}})
    return out


def signal_table(rows: list[dict], key: str, signals: Iterable[str]) -> list[dict]:
    """Per value of ``key``: in how many runs each signal was present (None: not recorded)."""
    signals = list(signals)
    out = []
    for (value,), rs in sorted(group(rows, key).items(), key=lambda kv: _sort_key(kv[0][0])):
        entry = {key: value, "n": len(rs)}
        for s in signals:
            present = [r[s] for r in rs if r.get(s) is not None]
            entry[s] = Rate(sum(1 for v in present if v), len(present)) if present else None
        out.append(entry)
    return out


def _sort_key(value):
    return (0, value) if isinstance(value, (int, float)) else (1, str(value))
