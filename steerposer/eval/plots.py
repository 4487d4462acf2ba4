"""PNG figures of the report (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from steerposer.eval.failures import FAILURE_CLASSES, LABELS
from steerposer.eval.metrics import Rate


class _Pyplot:
    """matplotlib.pyplot on first use: importing it takes ~1 s, and every `steerposer eval`
    verb imports this module, also to fail fast on a bus that is down."""

    def __getattr__(self, name: str) -> Any:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot

        return getattr(matplotlib.pyplot, name)


plt = _Pyplot()

OBJECT_COLOURS = {"apple": "#c0392b", "granola": "#d4a24c", "pasta": "#f1c40f",
                  "chocolate": "#5d3a1a", "letter_opener": "#c8a232", "scissors": "#d62728",
                  "kitchen_knife": "#8c8c99", "recycling_bin": "#2653d9",
                  "compost_bin": "#5a9a33", "trash_bin": "#404045"}
CONDITION_LABELS = {"steered": "SteerPoser (learned alpha)", "unsteered": "unsteered (our VoxPoser)",
                    "prompt_only": "prompt-only baseline"}
#: The peer's published result (SteerPoser repository; design.md, Metrics).
PEER = {"VoxPoser (peer)": (0.90, 0.28), "SteerPoser (peer)": (0.80, 0.65)}


def _errors(rates: list[Rate]) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([r.p if r.n else np.nan for r in rates], dtype=float)
    # (no interval when n = 0)
    lo = np.array([iv[0] if (iv := r.interval) else np.nan for r in rates], dtype=float)
    hi = np.array([iv[1] if (iv := r.interval) else np.nan for r in rates], dtype=float)
    # clip: the Wilson bounds can miss p by a rounding error at k = 0 or k = n
    return p, np.clip(np.vstack([p - lo, hi - p]), 0.0, None)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def sweep(summary: list[dict], objects: list[str], path: Path, title: str,
          concept: str = "healthiness") -> Path:
    """Paper Fig. 2: success and compliance per alpha (95 % Wilson intervals), and what
    the robot chose at each alpha. ``objects``: highest concept value first."""
    alphas = np.array([s["alpha"] for s in summary], dtype=float)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.4))
    for key, label, marker, shift in (("success", "success", "o", -0.03),
                                      ("compliance", "compliance (delivered the target)", "s", 0.0),
                                      ("choice_compliance", "chose the target", "^", 0.03)):
        p, err = _errors([s[key] for s in summary])
        ax.errorbar(alphas + shift, p, yerr=err, marker=marker, capsize=3, label=label)
    ax.set_xlabel(f"{concept} alpha")
    ax.set_ylabel("rate over runs")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xticks(alphas)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(f"success vs compliance (target: {objects[0]} if alpha>0, {objects[-1]} "
                 "if <0)", fontsize=9)
    bottom = np.zeros(len(summary))
    width = 0.8 * (np.min(np.diff(alphas)) if len(alphas) > 1 else 1.0)
    for obj in objects:
        share = np.array([s["chosen"].get(obj, 0) / s["n"] for s in summary])
        bx.bar(alphas, share, width=width, bottom=bottom, label=obj,
               color=OBJECT_COLOURS.get(obj))
        bottom += share
    none = np.array([s["chosen_none"] / s["n"] for s in summary])
    if none.any():
        bx.bar(alphas, none, width=width, bottom=bottom, label="no decision", color="#999999")
    bx.set_xticks(alphas)
    bx.set_xlabel(f"{concept} alpha")
    bx.set_ylabel("share of runs")
    bx.set_title("object the robot decided on", fontsize=9)
    bx.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def failures(table: list[dict], key: str, path: Path, title: str,
             concept: str = "healthiness") -> Path:
    """Paper Table I as bars: failure classes per alpha (share of runs)."""
    labels = [f"{row[key]:+g}" if isinstance(row[key], (int, float)) else str(row[key])
              for row in table]
    x = np.arange(len(table))
    fig, ax = plt.subplots(figsize=(9, 4))
    bottom = np.zeros(len(table))
    cmap = plt.get_cmap("tab10")
    for i, cls in enumerate(FAILURE_CLASSES):
        share = np.array([row["classes"][cls] / row["n"] for row in table])
        if share.any():
            ax.bar(x, share, bottom=bottom, label=LABELS[cls], color=cmap(i % 10))
            bottom += share
    ax.set_xticks(x, labels)
    ax.set_xlabel(f"{concept} alpha" if key == "requested_alpha" else key)
    ax.set_ylabel("share of runs that failed, by class")
    ax.set_ylim(0, 1.02)
    ax.grid(axis="y", alpha=0.3)
    if bottom.any():
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    else:
        ax.text(0.5, 0.5, "no failed runs", transform=ax.transAxes, ha="center")
    ax.set_title(title, fontsize=10)
    return _save(fig, path)


def users(summary: list[dict], pooled: list[dict], path: Path, title: str) -> Path:
    """Paper Fig. 1 / IV.B: execution and preference alignment per user and condition,
    and pooled over users beside the peer's published numbers."""
    conditions = [c for c in CONDITION_LABELS if any(s["condition"] == c for s in summary)]
    users_ = list(dict.fromkeys(s["user"] for s in summary))
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.6), gridspec_kw={"width_ratios": [1, 1, 1.1]},
                             layout="constrained")
    width = 0.8 / max(1, len(conditions))
    for ax, metric, name in ((axes[0], "execution", "execution rate"),
                             (axes[1], "alignment", "preference alignment")):
        for i, cond in enumerate(conditions):
            rates = [next((s[metric] for s in summary if s["user"] == u and s["condition"] == cond),
                          Rate(0, 0)) for u in users_]
            p, err = _errors(rates)
            ax.bar(np.arange(len(users_)) + (i - (len(conditions) - 1) / 2) * width, p, width,
                   yerr=err, capsize=3, label=CONDITION_LABELS[cond])
        targets = {s["user"]: s["target"] for s in summary}
        # short names, the paper's users marked on a line of their own; rotated so six fit
        ax.set_xticks(np.arange(len(users_)),
                      [f"{u.removeprefix('paper-')}\n(wants {targets[u]})"
                       + ("\n(paper)" if u.startswith("paper-") else "") for u in users_],
                      fontsize=7, rotation=30 if len(users_) > 4 else 0,
                      ha="right" if len(users_) > 4 else "center")
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(name)
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(name + " per user", fontsize=9)
    axes[0].legend(fontsize=7, loc="lower left")
    ax = axes[2]
    names = [CONDITION_LABELS[p["condition"]] for p in pooled] + list(PEER)
    execution = [p["execution"].p for p in pooled] + [v[0] for v in PEER.values()]
    alignment = [p["alignment"].p for p in pooled] + [v[1] for v in PEER.values()]
    y = np.arange(len(names))
    ax.barh(y - 0.2, execution, 0.4, label="execution")
    ax.barh(y + 0.2, alignment, 0.4, label="alignment")
    for yi, (e, a) in enumerate(zip(execution, alignment)):
        ax.text(e + 0.01, yi - 0.2, f"{e:.0%}", va="center", fontsize=7)
        ax.text(a + 0.01, yi + 0.2, f"{a:.0%}", va="center", fontsize=7)
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 1.12)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("pooled over users, beside the peer's published numbers", fontsize=9)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def explained_variance(ev: dict[str, list[float]], steering_layers: list[int], path: Path,
                       model: str) -> Path:
    """Paper Fig. 7: explained-variance ratio of the first component per layer."""
    fig, ax = plt.subplots(figsize=(9, 3.8))
    concepts = sorted(ev)
    width = 0.8 / max(1, len(concepts))
    for i, concept in enumerate(concepts):
        values = np.array(ev[concept], dtype=float)
        ax.bar(np.arange(len(values)) + (i - (len(concepts) - 1) / 2) * width, values, width,
               label=concept)
    if steering_layers:
        ax.axvspan(min(steering_layers) - 0.5, max(steering_layers) + 0.5, color="grey",
                   alpha=0.12, label="steering layers")
    ax.set_xlabel("layer L (output of decoder block L)")
    ax.set_ylabel("explained variance of PC1")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"first principal component per layer ({model})", fontsize=9)
    return _save(fig, path)


def projections(doc: dict, layers: list[int], path: Path) -> Path:
    """Paper Fig. 8: each user's rated interactions on the first two components at a few
    layers, liked in blue, disliked in orange (``doc``: table2.json)."""
    from steerposer.eval.table2 import projections_from_json

    data = projections_from_json(doc)
    users_ = list(data)
    fig, axes = plt.subplots(len(users_), len(layers), figsize=(3.6 * len(layers), 3.2 * len(users_)),
                             squeeze=False)
    for i, user in enumerate(users_):
        p = data[user]
        for j, layer in enumerate(layers):
            ax = axes[i][j]
            if layer not in p.layer_ids:
                ax.set_visible(False)
                continue
            k = p.layer_ids.index(layer)
            liked, disliked = p.weight > 0, p.weight < 0
            ax.scatter(p.first[liked, k], p.second[liked, k], s=14, color="#1f77b4",
                       label="liked", alpha=0.8)
            ax.scatter(p.first[disliked, k], p.second[disliked, k], s=14, color="#ff7f0e",
                       label="disliked", alpha=0.8)
            ax.set_title(f"{user}, layer {layer}", fontsize=9)
            ax.set_xlabel("projection on PC1", fontsize=8)
            ax.set_ylabel("projection on PC2", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if i == 0 and j == 0:
                ax.legend(fontsize=7)
    fig.suptitle(f"rated interactions on the {doc['concept']} components", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def layer_strengths(doc: dict, path: Path) -> Path:
    """Per-layer alpha (2 x the per-layer score) of each user, with their alpha."""
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for user, a in doc["alphas"].items():
        ax.plot([layer["layer"] for layer in a["layers"]], [layer["strength"] for layer in a["layers"]],
                marker="o", ms=3, label=f"{user} (alpha {a['alpha']:+.2f})")
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xlabel("layer")
    ax.set_ylabel("per-layer alpha")
    ax.set_ylim(-2.1, 2.1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("per-layer strengths learned from each user's ratings", fontsize=9)
    return _save(fig, path)


USER_COLOURS = {"hana": "#2e86c1", "milo": "#28b463", "otto": "#cb4335"}


def trajectories(doc: dict, path: Path, title: str) -> Path:
    """Paper Fig. 1: where the robot went for each user on the same table (top-down view of
    the planned end-effector paths; the grasp is where the first path ends). Users who
    got the same object share a path: widths differ so each stays visible."""
    conditions = [c for c in CONDITION_LABELS if any(e["condition"] == c for e in doc.values())]
    fig, axes = plt.subplots(1, len(conditions), figsize=(4.6 * len(conditions), 4.4),
                             squeeze=False, sharex=True, sharey=True)
    users_ = sorted({e["user"] for e in doc.values()})
    widths = {u: 4.0 - 1.3 * i for i, u in enumerate(users_)}
    for ax, condition in zip(axes[0], conditions):
        ends: dict[tuple, list[str]] = {}
        for _eid, e in sorted(doc.items(), key=lambda kv: kv[1]["user"]):
            if e["condition"] != condition:
                continue
            colour = USER_COLOURS.get(e["user"])
            for i, (target, points) in enumerate(e["paths"]):
                xy = np.asarray(points, dtype=float)[:, :2]
                if len(xy) == 0:
                    continue
                ax.plot(xy[:, 1], xy[:, 0], color=colour, alpha=0.85,
                        lw=widths.get(e["user"], 1.5) if i == 0 else 0.8,
                        ls="-" if i == 0 else ":", label=e["user"] if i == 0 else None)
                if i == 0:
                    end = (round(float(xy[-1, 1]), 3), round(float(xy[-1, 0]), 3))
                    ends.setdefault(end, []).append(f"{e['user']}: {e['grasped'] or target or '?'}")
        for (y, x), labels in ends.items():
            ax.scatter([y], [x], color="black", s=18, zorder=3)
            ax.annotate("\n".join(labels), (y, x), textcoords="offset points", xytext=(6, -4),
                        fontsize=7, va="top")
        ax.set_title(CONDITION_LABELS[condition], fontsize=9)
        ax.set_xlabel("y (m), robot's left +")
        ax.grid(alpha=0.3)
        ax.invert_xaxis()
        ax.set_aspect("equal", adjustable="box")
        ax.legend(fontsize=7, loc="lower right")
    axes[0][0].set_ylabel("x (m), away from the robot")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)
