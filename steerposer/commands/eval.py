"""``steerposer eval``: the paper's experiments through the real system, with a report.

    steerposer eval sweep     success vs compliance over alpha (Fig. 2) + failure modes
    steerposer eval failures  the same runs, read for Table I (or --from an earlier folder)
    steerposer eval users     the reference users: learned alpha vs unsteered vs prompt-only
    steerposer eval table2    Table II, Fig. 7, Fig. 8 (calibrator, vectors, projections)
    steerposer eval all       everything above in one results folder
    steerposer eval report    rebuild a folder's report from its files (--from DIR)

Every episode is a TaskRequested on the bus, run by the planner and closed with
EpisodeClosed, so every run is in the event log afterwards (``steerposer query``).
Missing services are started (``steerposer up --only ...``) and stopped at the end.
Outputs under --out (default results/<timestamp>/): report.md, runs.parquet, meta.json,
summary.json, table2.json, img/*.png. The evaluation uses its own held-out phrasings
and scene seeds (steerposer/eval/heldout.py).
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from steerposer.cli_args import between, positive_seconds
from steerposer.cli_errors import CliError

DOCS = Path(__file__).resolve().parents[2] / "docs"
#: docs/results.md keeps everything above this line when a report is published into it
#: (the hand-written reading of the numbers).
READING_END = "<!-- reading:end -->"


def _alphas(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if not values or any(not -2.0 <= v <= 2.0 for v in values):
        raise argparse.ArgumentTypeError("alphas must be in [-2, 2], e.g. -2,0,2")
    return tuple(sorted(set(values)))


def _users(text: str) -> tuple[str, ...]:
    from steerposer.eval.plan import REFERENCE_USERS

    users = tuple(u.strip() for u in text.split(",") if u.strip())
    unknown = [u for u in users if u not in REFERENCE_USERS]
    if not users or unknown:
        raise argparse.ArgumentTypeError(f"reference users are {', '.join(REFERENCE_USERS)}; "
                                         f"got {text!r}")
    return users


def _favourites(text: str) -> tuple[str, ...]:
    from steerposer.eval.loop import LOOP_TASTES

    favourites = tuple(dict.fromkeys(f.strip() for f in text.split(",") if f.strip()))
    known = {f for tastes in LOOP_TASTES.values() for f in tastes}
    unknown = [f for f in favourites if f not in known]
    if not favourites or unknown:
        raise argparse.ArgumentTypeError(
            "loop favourites are, per scene: " + "; ".join(
                f"{scene}: {', '.join(t)}" for scene, t in LOOP_TASTES.items())
            + f"; got {text!r}")
    return favourites


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError("must be >= 0")
    return value


def _phrasings(text: str) -> int:
    from steerposer.eval.heldout import EVAL_PHRASINGS

    value = _positive_int(text)
    if value > len(EVAL_PHRASINGS):
        raise argparse.ArgumentTypeError(f"there are {len(EVAL_PHRASINGS)} held-out phrasings")
    return value


EXPERIMENTS = {"sweep": ("sweep",), "failures": ("sweep",), "users": ("users",),
               "table2": ("table2",), "loop": ("loop",),
               "all": ("sweep", "users", "loop", "table2")}


def cmd_eval(args: argparse.Namespace) -> int:
    from steerposer.eval import experiments, heldout, plan

    if args.verb == "report" or (args.verb == "failures" and args.from_dir):
        if not args.from_dir:
            raise CliError("eval report needs --from DIR (a results folder)", 2)
        out, summary = experiments.rebuild(args.from_dir, args.out, from_log=args.from_log)
        return _finish(args, out, summary)
    if args.from_log:
        raise CliError("--from-log goes with --from DIR (`eval report` / `eval failures`)", 2)
    if args.from_dir:
        raise CliError(f"--from is for `eval report` and `eval failures`, not `eval {args.verb}`", 2)
    from steerposer.eval.loop import LOOP_TASTES

    scene = args.scene
    elsewhere = [u for u in args.users or () if plan.REFERENCE_USERS[u].scene != scene]
    if elsewhere:
        raise CliError(f"{', '.join(elsewhere)}: not a reference user of scene {scene!r} "
                       f"(its users: {', '.join(plan.default_users(scene)) or 'none'})", 2)
    if args.phrasings and args.phrasings > len(heldout.phrasings(None, scene)):
        raise CliError(f"scene {scene!r} has {len(heldout.phrasings(None, scene))} held-out "
                       "phrasings", 2)
    config = experiments.EvalConfig(
        experiments=EXPERIMENTS[args.verb], verb=args.verb, runs=args.runs, seed=args.seed,
        quick=args.quick, alphas=args.alphas or plan.SWEEP_ALPHAS, scene=scene,
        users=args.users or plan.default_users(scene), n_phrasings=args.phrasings,
        out=args.out, start=not args.no_start, steering_mode=args.steering_mode,
        scene_order=args.scene_order, loop_train=args.loop_train, loop_test=args.loop_test,
        loop_favourites=args.loop_favourites or tuple(LOOP_TASTES[scene]),
        episode_timeout=args.episode_timeout, startup_timeout=args.startup_timeout,
        progress=not args.no_progress, robots=args.robots,
        share_episodes=not args.no_shared_episodes)
    out, summary = experiments.run(config)
    return _finish(args, out, summary)


def _finish(args, out: Path, summary: dict) -> int:
    if args.docs:
        publish_to_docs(out, name=args.docs_name)
    report = out / "report.md"
    if args.json:
        print(json.dumps({"out": str(out), "report": str(report),
                          "runs": str(out / "runs.parquet") if (out / "runs.parquet").exists() else None,
                          "tag": summary.get("tag"), "summary": compact(summary),
                          "docs": str(DOCS / f"{args.docs_name}.md") if args.docs else None}))
    else:
        for line in _human(summary):
            print(line)
        print(f"report: {report}")
        if args.docs:
            print(f"published to {DOCS / (args.docs_name + '.md')} and "
                  f"{DOCS / 'img' / args.docs_name}/")
    return 0


def compact(summary: dict) -> dict:
    """The headline numbers of a summary (for --json)."""
    out: dict = {}
    for s in summary.get("sweep", []):
        out.setdefault("sweep", {})[f"{s['alpha']:+g}"] = {
            "n": s["n"], "success": s["success"]["p"], "compliance": s["compliance"]["p"],
            "chose_target": s["choice_compliance"]["p"], "chosen": s["chosen"]}
    for s in summary.get("users", []):
        out.setdefault("users", {}).setdefault(s["user"], {})[s["condition"]] = {
            "n": s["n"], "execution": s["execution"]["p"], "alignment": s["alignment"]["p"],
            "alpha_used": s["alpha_used"]}
    for p in summary.get("pooled", []):
        out.setdefault("pooled", {})[p["condition"]] = {
            "n": p["n"], "execution": p["execution"]["p"], "alignment": p["alignment"]["p"]}
    return out


def _pct(value) -> str:
    return "—" if value is None else f"{value:.0%}"


def _human(summary: dict) -> list[str]:
    lines = []
    for s in summary.get("sweep", []):
        lines.append(f"alpha {s['alpha']:+.1f}: success {_pct(s['success']['p'])}, compliance "
                     f"{_pct(s['compliance']['p'])}, chose {s['chosen']} (n={s['n']})")
    for s in summary.get("users", []):
        lines.append(f"{s['user']} / {s['condition']}: execution {_pct(s['execution']['p'])}, "
                     f"alignment {_pct(s['alignment']['p'])} (n={s['n']})")
    return lines


def publish_to_docs(results: Path, docs: Path = DOCS, name: str = "results") -> Path:
    """Write ``results``' report as docs/<name>.md (PNGs under docs/img/<name>/),
    keeping the hand-written reading above ``READING_END`` if the file has one."""
    from steerposer.eval import experiments

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_\-]{0,63}", name):
        raise CliError(f"--docs-name must be a plain file name, not {name!r}", 2)
    target = docs / f"{name}.md"
    reading = ""
    if target.is_file():
        text = target.read_text(encoding="utf-8")
        if READING_END in text:
            reading = text.split(READING_END, 1)[0] + READING_END + "\n\n"
    experiments.rebuild(results, docs, img_dir=docs / "img" / name, img_prefix=f"img/{name}/",
                        report_name=f"{name}.md", write_data=False)
    generated = target.read_text(encoding="utf-8")
    if reading:
        # below a hand-written reading the report is a section: every heading one level down
        generated = re.sub(r"^(#+) ", lambda m: "#" + m.group(1) + " ", generated, flags=re.M)
    target.write_text(reading + generated, encoding="utf-8")
    return target


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="the paper's experiments, with plots and a report",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("verb", choices=["sweep", "failures", "users", "loop", "table2", "all",
                                    "report"])
    p.add_argument("--scene", choices=["snacks", "safety", "eco"], default="snacks",
                   help="the scene, and so the concept steered: snacks (healthiness, the "
                        "default), safety (a tool to open a parcel), eco (a bottle into a bin)")
    p.add_argument("--runs", type=_positive_int, default=10,
                   help="runs per condition (default 10): per alpha, per user and condition")
    p.add_argument("--seed", type=_seed, default=0,
                   help="evaluation seed: picks the held-out scene seeds (default 0)")
    p.add_argument("--quick", action="store_true",
                   help="a small run (2 runs per condition, 2 phrasings): `eval all --quick` "
                        "took 2.9 min on a quiet 2-core CPU, 9.6 under load (docs/benchmarks.md)")
    p.add_argument("--out", type=Path, help="results folder (default results/<timestamp>/)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--alphas", type=_alphas, default=None,
                   help="sweep alphas, comma-separated: --alphas=-2,0,2 (default -2,-1,-0.5,0,0.5,1,2)")
    p.add_argument("--users", type=_users, default=None,
                   help="reference users, comma-separated (default: the scene's: snacks "
                        "hana,milo,otto (+ the paper's), safety sol,ivy,rex, eco nora,tom)")
    p.add_argument("--phrasings", type=_phrasings, default=None,
                   help="use the first N held-out phrasings (default all 8)")
    p.add_argument("--steering-mode", choices=["decision", "planner"],
                   help="start the planner in this mode (only when the eval starts it)")
    p.add_argument("--scene-order", choices=["rotate", "fixed"], default="fixed",
                   help="fixed (default): the shipped scene, whose objects the sim lists in "
                        "a seed-dependent order; rotate: copies of the scene with the "
                        "object list rotated per run (each copy shuffled by the sim too)")
    p.add_argument("--loop-train", type=_positive_int, default=5,
                   help="loop: rated episodes per new user (default 5; --quick: 2)")
    p.add_argument("--loop-test", type=_positive_int, default=10,
                   help="loop: asks counted after the ratings (default 10; --quick: 4)")
    p.add_argument("--loop-favourites", type=_favourites, default=None,
                   help="loop: the new users' favourites, comma-separated (default: all "
                        "three of the scene's, e.g. apple,granola,chocolate)")
    p.add_argument("--no-start", action="store_true",
                   help="do not start missing services; fail instead")
    p.add_argument("--robots", type=between(1, 8, kind=int), default=None, metavar="N",
                   help="robots to start when the eval starts the sim and planner; their "
                        "episodes run side by side (default: 2 on a machine of 2 cores or "
                        "more, else 1). A running stack is used with the robots it has")
    p.add_argument("--no-shared-episodes", action="store_true",
                   help="run every user's unsteered (and identical prompt-only) request as an "
                        "episode of its own; by default one episode serves every run of the "
                        "same request on the same table with the same alpha override (who "
                        "asks plays no part in such an episode)")
    p.add_argument("--episode-timeout", type=positive_seconds, default=900.0,
                   help="seconds one episode may take (default 900: the first ones are cold)")
    p.add_argument("--startup-timeout", type=positive_seconds, default=1800.0)
    p.add_argument("--from", dest="from_dir", type=Path,
                   help="report/failures: an existing results folder to rebuild from")
    p.add_argument("--from-log", action="store_true",
                   help="with --from: re-read the folder's episodes from the running event "
                        "log (and re-classify them) instead of its files")
    p.add_argument("--docs", action="store_true",
                   help="also publish the report as docs/results.md (+ docs/img/results/)")
    p.add_argument("--docs-name", default="results",
                   help="with --docs: publish as docs/NAME.md and docs/img/NAME/")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_eval)
