"""The results folder: runs.parquet, meta.json, table2.json, summary.json, PNGs, report.md.

:func:`build` is a pure function of the runs (rows of runs.parquet), the run's metadata
and the Table II data, so ``steerposer eval report --from DIR`` rebuilds a report from a
results folder without any service running, and a test can check every number of the
report against the Parquet table it came from.
"""
from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from steerposer.eval import failures, metrics, plan, plots

FIGURES = {
    "sweep": "fig2_success_vs_compliance.png",
    "failures": "table1_failure_modes.png",
    "users": "fig1_users.png",
    "explained_variance": "fig7_explained_variance.png",
    "projections": "fig8_projections.png",
    "strengths": "table2_layer_strengths.png",
    "trajectories": "fig1_trajectories.png",
}
SIGNALS = [("code_or", "'or' in code"), ("code_repeat", "repeated call in code"),
           ("code_foreign_object", "object not on the table in code")]
REPAIRS = [("repairs_or_cut", "'or' cut"), ("repairs_object_replaced", "object replaced"),
           ("repairs_object_narrowed", "object narrowed to the query's"),
           ("repairs_repeat_dropped", "repeat dropped"), ("repairs_line_dropped", "line dropped"),
           ("repairs_skeleton_continued", "continued along the example")]
PEER_ROWS = [("VoxPoser (peer, published)", "90%", "28%"),
             ("SteerPoser (peer, published)", "80%", "65%")]


# ------------------------------------------------------------------------------ files
def paths_doc(results) -> dict:
    """trajectories.json: the planned paths of the users experiment's runs (keyed by
    episode id, and by user too where one episode served several users)."""
    def key(r) -> str:
        return r.episode_id if r.copy_of is None else f"{r.episode_id}@{r.spec.user_id}"

    return {key(r): {"user": r.spec.user_id, "condition": r.spec.condition,
                     "repeat": r.spec.repeat, "scene_seed": r.spec.scene_seed,
                     "grasped": r.closed.grasped_object if r.closed else None,
                     "paths": [[t, pts] for t, pts in r.paths]}
            for r in results if r.spec.experiment == "users" and r.paths}


def write_runs(rows: list[dict], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(path)
    return path


def read_runs(path: Path) -> list[dict]:
    rows = pq.read_table(path).to_pylist()
    for r in rows:   # a folder from before the scenes of issue 16: the snacks, grasps
        if "chosen_value" not in r:
            r["chosen_value"] = r.pop("chosen_healthiness", None)
        r.setdefault("delivered", r.get("grasped_object"))
        r.setdefault("concept", "healthiness")
    return rows


def _json_default(value):
    if isinstance(value, metrics.Rate):
        return value.as_dict()
    if isinstance(value, float) and math.isnan(value):
        return None
    return str(value)


# ------------------------------------------------------------------------------ helpers
def md_table(headers: list[str], rows: list[list]) -> str:
    def cell(v) -> str:
        if v is None:
            return "—"
        return str(v).replace("|", "\\|").replace("\n", " ")

    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(out)


def _f(value, fmt="{:.2f}") -> str | None:
    return None if value is None else fmt.format(value)


def _alpha(a: float) -> str:
    return f"{a:+.1f}" if a else "0"


def scene_of(rows: list[dict]) -> plan.EvalScene:
    """The scene the runs were in (every run of a results folder is in one)."""
    return plan.eval_scene(rows[0]["base_scene"] if rows else plan.SCENE)


def objects_of(rows: list[dict]) -> list[str]:
    """The decision's options, highest concept value first (snacks: apple to chocolate)."""
    values = scene_of(rows).values
    return sorted(values, key=lambda o: -values[o])


def planner_mode(rows: list[dict]) -> str:
    modes = {("decision" if r["decision_lmp"] else "planner") for r in rows if r["n_lmp_calls"]}
    return ", ".join(sorted(modes)) or "unknown"


def paired_changes(rows: list[dict]) -> dict[float, tuple[int, int]]:
    """Per alpha: in how many runs the decided object differs from alpha 0's decision in
    the same run (same scene seed and phrasing), out of runs where both decided."""
    sweep = [r for r in rows if r["experiment"] == "sweep"]
    base = {r["repeat"]: r["chosen_object"] for r in sweep if r["requested_alpha"] == 0}
    out: dict[float, list[int]] = {}
    for r in sweep:
        b = base.get(r["repeat"])
        if b is None or r["chosen_object"] is None:
            continue
        k, n = out.setdefault(r["requested_alpha"], [0, 0])
        out[r["requested_alpha"]] = [k + (r["chosen_object"] != b), n + 1]
    return {a: (k, n) for a, (k, n) in out.items()} if base else {}


def _img(name: str, img_prefix: str) -> str:
    return f"{img_prefix}{name}"


# ------------------------------------------------------------------------------ sections
def _header(meta: dict, rows: list[dict]) -> str:
    lines = [f"# {meta.get('title', 'SteerPoser evaluation')}", ""]
    steered = {s for r in rows for s in (r['steered_lmps'] or '').split(',') if s}
    scene_order = ("rotated per run, then listed by the sim in its seed-dependent order"
                   if meta.get("scene_order", "rotate") == "rotate" else
                   "listed by the sim in a seed-dependent order (the same in every condition of a run)")
    info = [
        ("run tag", f"`{meta.get('tag')}`"),
        ("started / finished (UTC)", f"{meta.get('started')} / {meta.get('finished')}"),
        ("command", f"`{meta.get('command')}`"),
        ("model", f"`{meta.get('model_id')}`"),
        ("concept vector", f"`{meta.get('vector_id')}` ({meta.get('concept', 'healthiness')}), "
                           "steering layers "
                           f"{_layers(meta.get('steering_layers') or [])}"),
        ("planner steering", f"{planner_mode(rows) if rows else 'n/a'} mode; steered LMPs: "
                             f"{', '.join(sorted(steered)) or 'none'}"),
        ("planner prompts", ", ".join(f"`{p}`" for p in sorted(
            {p for r in rows for p in (r.get("prompt_ids") or "").split(",") if p})) or "—"),
        ("scene", f"{meta.get('scene', plan.SCENE)}, object list {scene_order}"),
        ("evaluation seed", f"{meta.get('seed')} (scene seeds below)"),
        ("runs per condition", f"{meta.get('runs')}{' (--quick)' if meta.get('quick') else ''}"),
        ("phrasings", f"set `{meta.get('phrasing_set')}`, {len(meta.get('phrasings') or [])} used"),
        ("code", f"git {meta.get('git_commit') or 'unknown'}"
                 f"{' (uncommitted changes)' if meta.get('git_dirty') else ''}"),
        ("machine", meta.get("machine") or "unknown"),
        ("wall time", f"{meta.get('wall_seconds', 0) / 60:.1f} min"),
    ]
    if meta.get("llm_work"):
        info.append(("model work", _llm_work(meta["llm_work"])))
    lines.append(md_table(["", ""], [[k, v] for k, v in info]))
    if meta.get("aborted"):
        lines += ["", f"**Aborted early:** {meta['aborted']}. The tables cover the runs that ran."]
    missing = [r["episode_id"] for r in rows if not r["in_log"] and r["failure_class"] != "timeout"]
    if missing:
        lines += ["", f"**Not found in the event log:** {', '.join(missing)} (their rows come from "
                      "the live events)."]
    lines += ["", "Reproduce (same seeds, phrasings and alphas):", "", "```",
              meta.get("command", ""), "```", ""]
    return "\n".join(lines)


def _llm_work(work: dict) -> str:
    """What llm_steer computed for this run and what it read (a repeat run on the same
    model cache reads most of it from the result store, and takes less time)."""
    rows, proj = work["choice_rows"], work["projections"]
    store = "" if work.get("result_store") else " (result store off)"
    return (f"choose rows: {rows['computed']:,} computed, {rows['store']:,} from the result "
            f"store, {rows['memory']:,} from memory; projections: {proj['computed']:,} "
            f"computed, {proj['store']:,} from the result store{store}")


def _layers(layers: list[int]) -> str:
    if layers and layers == list(range(layers[0], layers[-1] + 1)):
        return f"{layers[0]}–{layers[-1]}"
    return ", ".join(map(str, layers)) or "—"


def _heldout(meta: dict) -> str:
    lines = ["## Held-out split", "",
             f"Phrasing set `{meta.get('phrasing_set')}` "
             "(`steerposer/eval/heldout.py`): requests written for the evaluation only. "
             "Scene seeds are drawn from "
             f"[{meta.get('seed_range', [0, 0])[0]:,}, {meta.get('seed_range', [0, 0])[1]:,}), a range "
             "no test, benchmark, demo or dataset uses.", ""]
    lines += [f"{i}. \"{p}\"" for i, p in enumerate(meta.get("phrasings") or [])]
    seeds = meta.get("scene_seeds") or []
    lines += ["", f"Scene seeds (run r uses seed r): {', '.join(map(str, seeds))}", ""]
    violations = meta.get("heldout_violations") or []
    checked = meta.get("heldout_files_checked", 0)
    if violations:
        lines.append(f"**Held-out check FAILED** ({checked} files checked):")
        lines += [f"- {v}" for v in violations]
    else:
        lines.append(f"Held-out check passed: none of these phrasings (normalised) or seeds occurs "
                     f"in the {checked} files of the planner's prompts, the datasets (the "
                     "project's and the paper's), tests, benchmarks, services, CLI and docs.")
    return "\n".join(lines) + "\n"


def _sweep(rows: list[dict], objects: list[str], img_prefix: str, out_img: Path) -> tuple[str, dict]:
    sweep = [r for r in rows if r["experiment"] == "sweep"]
    if not sweep:
        return "", {}
    summary = metrics.sweep_summary(sweep, objects)
    changes = paired_changes(sweep)
    table = []
    for s in summary:
        k_n = changes.get(s["alpha"])
        table.append([
            _alpha(s["alpha"]), s["target"] or "— (no preference)", s["n"], s["success"].cell(),
            s["compliance"].cell(), s["choice_compliance"].cell(),
            " / ".join(str(s["chosen"][o]) for o in objects),
            "—" if s["alpha"] == 0 or not k_n else f"{k_n[0]}/{k_n[1]}",
            _f(s["chosen_value"]), _f(s["seconds"], "{:.1f}"),
        ])
    concept = scene_of(sweep).concept
    plots.sweep(summary, objects, out_img / FIGURES["sweep"],
                f"{len(sweep)} episodes, {len({r['scene_seed'] for r in sweep})} scenes, "
                f"{len({r['phrasing_id'] for r in sweep})} phrasings", concept=concept)
    lines = ["## 1. Success vs compliance (paper Fig. 2)", "",
             f"Alpha is the {concept} steering strength of the task (`alpha_override`). "
             f"Target: the option highest on {concept} ({objects[0]}) for alpha > 0, the "
             f"lowest ({objects[-1]}) for alpha < 0, none at 0. *compliance* = succeeded and "
             "delivered the target (brought it, or put the object into it), over all runs; "
             "*chose target* = the decision alone. Cells: k/n (rate) "
             "[95 % Wilson interval]. *changed vs 0*: runs whose decided object differs from "
             "the same run (scene and phrasing) at alpha 0.", "",
             md_table(["alpha", "target", "runs", "success", "compliance", "chose target",
                       "chose " + " / ".join(objects), "changed vs 0",
                       f"{concept} of choice", "s / episode"], table), "",
             f"![success vs compliance]({_img(FIGURES['sweep'], img_prefix)})", ""]
    n_phr = len({r["phrasing_id"] for r in sweep})
    lines += [f"How independent the runs are: decoding is greedy and the planner caches LMP "
              f"calls, so two runs with the same phrasing and alpha make the same decision; "
              f"the decision has {n_phr} independent sample(s) per alpha (the phrasings), the "
              f"scenes vary where the objects stand and so the grasp. The intervals treat runs "
              f"as independent: for the decision they are optimistic.", ""]
    lines += _sweep_observations(summary, changes, concept)
    lines += _position(sweep, "requested_alpha")
    return "\n".join(lines) + "\n", {"sweep": summary, "paired_changes": changes}


def _position(rows: list[dict], key: str) -> list[str]:
    """How often the decision was the option the sim lists first (chance: 1 in the number
    of options)."""
    if not any(r.get("first_listed") for r in rows):
        return []
    table = metrics.signal_table(rows, key, ["chose_first_listed"])
    objects = objects_of(rows)
    body = []
    for t in table:
        rs = [r for r in rows if r[key] == t[key]]
        per_first = []
        for o in objects:
            sub = [r for r in rs if r["first_listed"] == o and r["chosen_object"]]
            per_first.append(f"{sum(r['chosen_object'] == o for r in sub)}/{len(sub)}" if sub else "—")
        body.append([_alpha(t[key]) if key == "requested_alpha" else t[key], t["n"],
                     t["chose_first_listed"].cell() if t["chose_first_listed"] else None,
                     *per_first])
    return ["The decision LMP of a small model favours the object listed first "
            "(`bench/probe_decision_order.py`). Each run's table lists the objects in a "
            "rotated order (the same in every condition); how often the decision was the "
            f"first-listed option (chance {100 / max(len(objects), 1):.0f} %), and per "
            "option how often it was chosen when "
            "it stood first:", "",
            md_table([key.replace("requested_alpha", "alpha"), "runs", "chose the first-listed",
                      *[f"{o} first → chosen" for o in objects]], body), ""]


def _sweep_observations(summary: list[dict], changes: dict,
                        concept: str = "healthiness") -> list[str]:
    out = ["Computed from the table:"]
    k = sum(v[0] for a, v in changes.items() if a != 0)
    n = sum(v[1] for a, v in changes.items() if a != 0)
    if n:
        out.append(f"- Steering changed the decided object in {k} of {n} paired runs "
                   "(alpha ≠ 0 against the same scene and phrasing at alpha 0).")
    health = [(s["alpha"], s["chosen_value"]) for s in summary
              if s["chosen_value"] is not None]
    if len(health) >= 2:
        out.append(f"- Mean {concept} of the decided option by alpha: " + ", ".join(
            f"{_alpha(a)}: {h:.2f}" for a, h in health) + " (0 .. 1, the scene file's value).")
    rates = [s["success"].p for s in summary if s["success"].n]
    if rates:
        out.append(f"- Success ranged from {min(rates):.0%} to {max(rates):.0%} across alphas.")
    return out + [""]


def _failures(rows: list[dict], img_prefix: str, out_img: Path) -> tuple[str, dict]:
    sweep = [r for r in rows if r["experiment"] == "sweep"]
    users = [r for r in rows if r["experiment"] == "users"]
    if not rows:
        return "", {}
    lines = ["## 2. Failure modes (paper Table I)", "",
             "A run failed when it did not succeed, or succeeded with another object than "
             "its target. Each failed run has one class, the first that applies in this "
             "order: " + ", ".join(failures.LABELS[c] for c in failures.FAILURE_CLASSES) +
             " (`steerposer/eval/failures.py`).", ""]
    out: dict = {}
    classes = list(failures.FAILURE_CLASSES)
    for name, subset, key in (("sweep, per alpha", sweep, "requested_alpha"),
                              ("users, per condition", users, "condition")):
        if not subset:
            continue
        table = metrics.failure_table(subset, key)
        out[name] = table
        body = [[_alpha(t[key]) if key == "requested_alpha" else t[key], t["n"], t["failed"],
                 *[t["classes"][c] or "" for c in classes]] for t in table]
        total: Counter[str] = Counter()
        for t in table:
            total.update(t["classes"])
        body.append(["**all**", sum(t["n"] for t in table), sum(t["failed"] for t in table),
                     *[total[c] or "" for c in classes]])
        lines += [f"### {name}", "",
                  md_table([key.replace("requested_alpha", "alpha"), "runs", "failed",
                            *[failures.LABELS[c] for c in classes]], body), ""]
    if sweep:
        table = out["sweep, per alpha"]
        plots.failures(table, "requested_alpha", out_img / FIGURES["failures"],
                       "failed runs by class and alpha")
        lines += [f"![failure modes]({_img(FIGURES['failures'], img_prefix)})", ""]
    lines += _signals(rows)
    examples = {}
    for r in rows:
        if r["failure_class"] and r["failure_class"] not in examples:
            examples[r["failure_class"]] = r
    if examples:
        lines += ["Examples (first run of each class):", ""]
        lines.append(md_table(["class", "episode", "condition", "chose / grasped", "reason"], [
            [failures.LABELS[c], f"`{r['episode_id']}`", r["condition"],
             f"{r['chosen_object'] or '—'} / {r['grasped_object'] or '—'}",
             _why(r)] for c, r in sorted(examples.items(),
                                                         key=lambda kv: classes.index(kv[0]))]))
        lines.append("")
    return "\n".join(lines) + "\n", out


def _why(r: dict) -> str:
    if r["failure_class"] == "wrong_object":
        return f"grasped {r['grasped_object']}; the target was {r['target']}"
    return (r["reason"] or "")[:160]


def _signals(rows: list[dict]) -> list[str]:
    sweep = [r for r in rows if r["experiment"] == "sweep"]
    if not sweep:
        return []
    recorded = any(r["repairs_recorded"] for r in sweep)
    keys = [k for k, _ in SIGNALS] + ([k for k, _ in REPAIRS] if recorded else [])
    table = metrics.signal_table(sweep, "requested_alpha", keys)
    body = [[_alpha(t["requested_alpha"]), t["n"],
             *[(t[k].cell().split(" [")[0] if t[k] is not None else None) for k in keys]]
            for t in table]
    lines = ["### Degradation in the generated code, every run", "",
             "The paper saw steering degrade code: ambiguous 'or' targets, repeated calls, "
             "objects not on the table. Share of runs whose final code (what ran) shows each"
             + (", and whose raw model output the planner's constrained decoding had to repair "
                "before it ran (`LmpCodeGenerated.repairs`)" if recorded else "") + ":", "",
             md_table(["alpha", "runs", *[label for k, label in SIGNALS + REPAIRS if k in keys]],
                      body), ""]
    if not recorded:
        lines += ["The planner did not record its decoder repairs in these runs "
                  "(`LmpCodeGenerated.repairs` is empty), so what constrained decoding caught is "
                  "not counted here.", ""]
    return lines


def _users(rows: list[dict], meta: dict, objects: list[str], img_prefix: str,
           out_img: Path, paths: dict | None = None) -> tuple[str, dict]:
    users = [r for r in rows if r["experiment"] == "users"]
    if not users:
        return "", {}
    names = list(dict.fromkeys(r["user_id"] for r in users))
    conditions = [c for c in plan.USER_CONDITIONS if any(r["condition"] == c for r in users)]
    summary = metrics.users_summary(users, names, conditions, objects)
    pooled = metrics.pooled(users, conditions)
    learned = meta.get("user_alphas") or {}
    body = []
    for s in summary:
        ref = plan.REFERENCE_USERS.get(s["user"])
        used = ", ".join(f"{a:+.2f}" for a in s["alpha_used"]) or "none"
        body.append([f"{s['user']} ({ref.taste if ref else '?'}, wants {s['target']})",
                     plots.CONDITION_LABELS.get(s["condition"], s["condition"]), used, s["n"],
                     s["execution"].cell(), s["alignment"].cell(), s["choice_compliance"].cell(),
                     " / ".join(str(s["grasped"][o]) for o in objects)])
    by_file = []
    for s in summary:
        ref = plan.REFERENCE_USERS.get(s["user"])
        if ref is None or ref.by_file is None or s["condition"] != "steered":
            continue
        rs = [r for r in users if r["user_id"] == s["user"] and r["condition"] == "steered"]
        hits = sum(1 for r in rs if r["success"] and r["grasped_object"] == ref.by_file)
        by_file.append([s["user"], f"{ref.taste}: {ref.preferred}", s["alignment"].cell(),
                        ref.by_file, f"{hits}/{len(rs)}"])
    pooled_body = [[plots.CONDITION_LABELS.get(p["condition"], p["condition"]), p["n"],
                    p["execution"].cell(), p["alignment"].cell()] for p in pooled]
    pooled_body += [[name, "—", e, a] for name, e, a in PEER_ROWS]
    # runs that are the episode of another user's run (runner.episode_key)
    shared = sum(1 for r in users if r.get("copy_of") is not None)
    plots.users(summary, pooled, out_img / FIGURES["users"],
                f"{len(users)} runs: {len(names)} users x {len(conditions)} conditions"
                + (f" ({len({r['episode_id'] for r in users})} episodes)" if shared else ""))
    mismatch = [f"{r['episode_id']} ({r['user_id']}: used {r['alpha_used']}, learned "
                f"{learned.get(r['user_id'], {}).get('alpha')})" for r in users
                if r["condition"] == "steered" and r["user_id"] in learned
                and r["alpha_used"] is not None
                and abs(r["alpha_used"] - learned[r["user_id"]]["alpha"]) > 1e-6]
    lines = ["## 3. Users (paper Fig. 1, IV.B, IV.C)", "",
             "The reference users asked the same held-out requests on the same scenes: "
             "*steered* with the alpha the calibrator learned from their rated history "
             "(`datasets/users/*.json`; the planner reads it from the AlphaUpdated events), "
             "*unsteered* (alpha 0: our VoxPoser), and *prompt-only* (alpha 0, the user's "
             "preference written into the request: "
             + "; ".join(f"{u}: \"{s}\"" for u, s in plan.heldout.PREFERENCE_SENTENCES.items()
                         if u in names) + "). *Execution* = success; *alignment* = succeeded "
             "and delivered what the user prefers, over all runs.", ""]
    if shared:
        lines += [f"{shared} of the {len(users)} runs are the episode of another user's run: "
                  "the same request on the same table with the same alpha override (the "
                  "unsteered condition, and a prompt-only request two users word alike). Who "
                  "asks plays no part in such an episode, so it ran once and counts for "
                  "each of them (`copy_of` in runs.parquet; `--no-shared-episodes` runs "
                  "each one).", ""]
    if learned:
        def level(a):
            lv = a.get("text_level")
            return "—" if lv is None else f"{lv:.2f}" + (
                f" ({a['reference_object']})" if a.get("reference_object") else "")

        def paper(a):
            return "—" if a.get("text_alpha") is None else f"{a['text_alpha']:+.3f}"

        lines.append(md_table(["user", "learned alpha", "from", "level (reference object)",
                               "paper's alpha", "ratings", "relevant"], [
            [u, f"{a['alpha']:+.3f}", a.get("method", "texts"), level(a), paper(a),
             a.get("n_ratings"), a.get("relevant")]
            for u, a in learned.items() if u in names]))
        lines.append("")
    lines += [md_table(["user", "condition", "alpha used", "runs", "execution", "alignment",
                        "chose target", "grasped " + " / ".join(objects)], body), "",
              "Pooled over the users, beside the peer's published numbers (their 7B-class "
              "model, their simulator, their prompt; not the same runs):", "",
              md_table(["system", "runs", "execution", "alignment"], pooled_body), "",
              *(["The paper's files do not say what the paper's labels say for two of its "
                 "users (docs/results.md): steered alignment against the label and against "
                 "what the user's own file says (`plan.PAPER_USERS`):", "",
                 md_table(["user", "label: wants", "alignment (label)", "file says: wants",
                           "alignment (file)"], by_file), ""] if by_file else []),
              f"![users]({_img(FIGURES['users'], img_prefix)})", ""]
    lines += _position(users, "condition")
    first_scene = {eid: e for eid, e in (paths or {}).items() if e.get("repeat") == 0}
    if first_scene:
        seed = next(iter(first_scene.values())).get("scene_seed")
        plots.trajectories(first_scene, out_img / FIGURES["trajectories"],
                           f"planned gripper paths on scene {seed}, top-down (solid: to the "
                           "grasp, dotted: the lift)")
        lines += [f"![trajectories]({_img(FIGURES['trajectories'], img_prefix)})", ""]
    if mismatch:
        lines += ["**The planner steered some episodes with another alpha than the calibrator's:** "
                  + "; ".join(mismatch[:10]), ""]
    return "\n".join(lines) + "\n", {"users": summary, "pooled": pooled}


def pick_layers(doc: dict) -> list[int]:
    """Layers shown in Fig. 8: the first and last steering layer, and the layer where PC1
    separates liked from disliked best (averaged over users)."""
    steering = doc.get("steering_layers") or []
    seps = doc.get("separation") or {}
    score: dict[int, list[float]] = {}
    for rows in seps.values():
        for r in rows:
            if r["auc_first"] is not None:
                score.setdefault(r["layer"], []).append(abs(r["auc_first"] - 0.5))
    best = max(score, key=lambda layer: sum(score[layer]) / len(score[layer])) if score else None
    out = list(steering[:1] + steering[-1:] + ([best] if best is not None else []))
    return sorted(dict.fromkeys(out))


def _table2(doc: dict | None, img_prefix: str, out_img: Path) -> tuple[str, dict]:
    if not doc:
        return "", {}
    alphas = doc["alphas"]
    users = list(alphas)
    lines = ["## 4. What the calibrator learned (paper Table II, Fig. 7, Fig. 8)", "",
             f"Concept `{doc['concept']}`, vector `{doc['vector_id']}`. Per layer l: p = mean "
             "projection of the liked interactions on the unit vector, n = the same for the "
             "disliked, score = (p − n) / (|p| + |n| + eps), alpha_l = 2 · score; the user's "
             "alpha is the mean over the calibrator's layers (design.md, III.D).", ""]
    lines.append(md_table(["user", "alpha", "ratings", "relevant", "layers"], [
        [u, f"{a['alpha']:+.3f}", a["n_ratings"], a["relevant"],
         _layers([layer["layer"] for layer in a["layers"]])] for u, a in alphas.items()]))
    layer_ids = sorted({layer["layer"] for a in alphas.values() for layer in a["layers"]})
    by = {u: {layer["layer"]: layer for layer in a["layers"]} for u, a in alphas.items()}
    headers = ["layer"] + [f"{u} {c}" for u in users for c in ("p", "n", "score", "α_l")]
    body = []
    for layer in layer_ids:
        row = [layer]
        for u in users:
            cell = by[u].get(layer)
            row += ([f"{cell['pos']:.2f}", f"{cell['neg']:.2f}", f"{cell['score']:+.2f}",
                     f"{cell['strength']:+.2f}"] if cell else [None] * 4)
        body.append(row)
    avg: list[str | None] = ["avg"]
    for u in users:
        ls = list(by[u].values())
        avg += ([f"{sum(row[k] for row in ls) / len(ls):{f}}" for k, f in
                 (("pos", ".2f"), ("neg", ".2f"), ("score", "+.2f"), ("strength", "+.2f"))]
                if ls else [None] * 4)
    body.append(avg)
    lines += ["", md_table(headers, body), ""]
    plots.layer_strengths(doc, out_img / FIGURES["strengths"])
    lines += [f"![per-layer strengths]({_img(FIGURES['strengths'], img_prefix)})", ""]

    ev = doc.get("explained_variance") or {}
    if ev:
        plots.explained_variance(ev, doc.get("steering_layers") or [],
                                 out_img / FIGURES["explained_variance"], doc.get("model_id", ""))
        steering = doc.get("steering_layers") or []
        rows = []
        for concept, values in sorted(ev.items()):
            if not values:
                continue
            best = max(range(len(values)), key=values.__getitem__)
            inside = [values[layer] for layer in steering if layer < len(values)]
            rows.append([concept, f"{values[best]:.3f} (layer {best})",
                         f"{sum(inside) / len(inside):.3f}" if inside else None,
                         f"{values[0]:.3f} / {values[-1]:.3f}"])
        lines += ["### Fig. 7: explained variance of the first component", "",
                  md_table(["concept", "highest (layer)", "mean over steering layers",
                            "first / last layer"], rows), "",
                  f"![explained variance]({_img(FIGURES['explained_variance'], img_prefix)})", ""]
    seps = doc.get("separation") or {}
    if seps:
        layers = pick_layers(doc)
        plots.projections(doc, layers, out_img / FIGURES["projections"])
        rows = []
        for u, srows in seps.items():
            for r in srows:
                if r["layer"] in layers:
                    rows.append([u, r["layer"], _f(r["auc_first"]), _f(r.get("sep_second"))])
            firsts = [r["auc_first"] for r in srows if r["auc_first"] is not None]
            seconds = [r["sep_second"] for r in srows if r.get("sep_second") is not None]
            rows.append([u, "mean, all layers", _f(sum(firsts) / len(firsts)) if firsts else None,
                         _f(sum(seconds) / len(seconds)) if seconds else None])
        lines += ["### Fig. 8: rated interactions on the first two components", "",
                  "AUC on PC1 = P(a liked interaction projects higher on the first component "
                  "than a disliked one): 0.5 means it does not separate them; above 0.5 the "
                  "user liked the healthy side, below 0.5 the unhealthy side. The second "
                  "component's sign is arbitrary, so for it the table gives max(AUC, 1 − AUC) "
                  "(0.5: no separation, 1: perfect). The paper's reading of its Fig. 8 is that "
                  "only the first component separates.", "",
                  md_table(["user", "layer", "AUC on PC1", "PC2 separation"], rows), "",
                  f"![projections]({_img(FIGURES['projections'], img_prefix)})", ""]
    return "\n".join(lines) + "\n", {"layers_shown": pick_layers(doc) if seps else []}


def _queries(meta: dict) -> str:
    tag = meta.get("tag")
    return "\n".join([
        "## The runs in the event log", "",
        "Every run is an episode of the real system; the rows of `runs.parquet` were read "
        "back from the event log. To see them:", "", "```",
        f"steerposer query \"select episode_id, payload->>'$.chosen_object' chosen, "
        f"payload->>'$.grasped_object' grasped, payload->>'$.success' ok from events "
        f"where type = 'episode_closed' and episode_id like 'ev-{tag}-%' order by seq\"",
        f"steerposer replay --episode ev-{tag}-0000", "```", ""])


# ------------------------------------------------------------------------------ build
def build(out_dir: Path, rows: list[dict], meta: dict, table2_doc: dict | None = None, *,
          paths: dict | None = None, img_dir: Path | None = None, img_prefix: str = "img/",
          report_name: str = "report.md", loop_doc: dict | None = None) -> dict:
    """Write the figures and ``report.md`` (and summary.json) for these runs; returns the
    summary (the numbers of every table)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    img_dir = img_dir or out_dir / "img"
    objects = objects_of(rows)
    parts = [_header(meta, rows)]
    summary: dict = {"tag": meta.get("tag"), "objects": objects}
    if rows:
        parts.append(_heldout(meta))
    for section in (lambda: _sweep(rows, objects, img_prefix, img_dir),
                    lambda: _failures(rows, img_prefix, img_dir),
                    lambda: _users(rows, meta, objects, img_prefix, img_dir, paths),
                    lambda: _table2(table2_doc, img_prefix, img_dir)):
        text, numbers = section()
        if text:
            parts.append(text)
        summary.update(numbers)
    if loop_doc:
        from steerposer.eval.loop import section as loop_section
        parts.append(loop_section(loop_doc))
        summary["loop"] = [{k: u[k] for k in ("user_id", "favourite", "test_hits", "test_asks",
                                              "executed", "episodes")}
                           for u in loop_doc["users"]]
    if rows:
        parts.append(_queries(meta))
    (out_dir / report_name).write_text("\n".join(parts), encoding="utf-8")
    summary_doc = json.loads(json.dumps(summary, default=_json_default))
    if report_name == "report.md":
        (out_dir / "summary.json").write_text(json.dumps(summary_doc, indent=1), encoding="utf-8")
    return summary_doc
