"""Planner benchmarks and the issue's end-to-end checks, on the real default model and sim.

    python bench/bench_planner.py timing [--repeats 2]
        one episode's wall time split into LLM (cold vs warm prefix cache, and with the
        LMP cache), planning, sandbox and sim; prints ratios.

    python bench/bench_planner.py profile [--warm 2] [--top 30] [--show-code]
        where a warm episode's time goes: one cold episode, then --warm warm ones (prefix
        cache warm, LMP cache off) split per LMP call with a digest of their code, then a
        cProfile of one more.

    python bench/bench_planner.py decision [--alphas -1.5,0,1.5]
        the decision LMP alone (llm_steer's choose, no sim): mean healthiness of the
        choice per phrasing ("narrative", "chat") and alpha, over the snack requests.

    python bench/bench_planner.py eval [--episodes 20] [--alpha 1.5] [--modes decision,planner]
        N "grab me a snack"-like episodes on random scenes at alpha 0, then the same
        scenes at healthiness +alpha and -alpha, per steering mode ("decision": steered
        decision LMP, code unsteered; "planner": the planner LMP steered). Writes
        results/planner_eval/{results.json,report.md,picks.png} and prints the table.

Both run llm_steer's SteerEngine and the sim's SimWorld in this process (the same code
the services run; the bus adds about 0.3 ms per request). The machine is shared: run
with ``nice -n 10``; numbers are wall-clock and move with the machine's load, which
the output states.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import sys
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
from services.llm_steer.settings import omp_environment  # noqa: E402

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

omp_environment()   # as the service sets it, before torch loads

INSTRUCTIONS = [
    "grab me a snack", "I'm hungry, bring me something to eat", "can you get me a snack?",
    "get me something to eat", "bring me a snack please", "I could use a snack",
    "fetch me a bite to eat", "hand me something to snack on", "pick a snack for me",
    "give me something to eat",
]


def load_engine(data_dir: Path):
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings

    common = CommonSettings(data_dir=data_dir)
    cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(REPO / "data" / "models")
    engine = SteerEngine(LlmSteerSettings(model_cache_dir=cache), common)
    if "healthiness" not in engine.vectors:
        print("training the built-in healthiness vector (once per data dir)...", flush=True)
        engine.train_builtin(["healthiness"])
        engine.reload_vectors()
    return engine


def make_runner(engine, world, mode: str, lmp_cache: bool):
    from services.planner.episode import EpisodeOptions, EpisodeRunner
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime

    runtime = LmpRuntime(EngineLanguageModel(engine), lmp_cache=lmp_cache)
    return EpisodeRunner(runtime, world, lambda event: None, EpisodeOptions(steering_mode=mode))


def run_episode(runner, instruction: str, seed: int, alpha: dict[str, float]):
    from schemas.events import TaskRequested

    task = TaskRequested(source="bench", user_id="bench", instruction=instruction, scene_seed=seed)
    return runner.run(task, alpha)


def load_average() -> str:
    try:
        return ", ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


# ---------------------------------------------------------------------------------- timing
def cmd_timing(args) -> int:
    from services.sim.world import SimWorld

    engine = load_engine(Path(args.data_dir))
    rows = []
    with SimWorld() as world:
        cold = make_runner(engine, world, "decision", lmp_cache=False)
        engine.prefix_cache.clear()
        rows.append(("cold (empty prefix cache, no LMP cache)", run_episode(cold, INSTRUCTIONS[0], 7, {})))
        for i in range(args.repeats):
            rows.append((f"warm prefix cache #{i + 1}", run_episode(cold, INSTRUCTIONS[0], 7, {})))
        lookup = engine.settings.lookup_tokens
        engine.settings.lookup_tokens = 0          # the same episode, one token per pass
        no_lookup = run_episode(cold, INSTRUCTIONS[0], 7, {})
        engine.settings.lookup_tokens = lookup
        rows.append(("warm prefix cache, prompt lookup off", no_lookup))
        cached = make_runner(engine, world, "decision", lmp_cache=True)
        run_episode(cached, INSTRUCTIONS[0], 7, {})            # fills the LMP cache
        rows.append(("warm + LMP cache, new request (planner regenerated)",
                     run_episode(cached, INSTRUCTIONS[3], 7, {})))
        rows.append(("warm + LMP cache, same request", run_episode(cached, INSTRUCTIONS[0], 7, {})))
    print(f"\nload average during the run: {load_average()} (2 cores)")
    print("| run | LLM s | planning s | sandbox s | sim s | total s | LLM calls | new tokens | success |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, rep in rows:
        t = rep.timings
        calls = sum(c.llm_calls for c in rep.calls)
        tokens = sum(c.new_tokens for c in rep.calls)
        print(f"| {name} | {t['llm']:.1f} | {t['planning']:.2f} | {t['sandbox']:.2f} | {t['sim']:.2f} "
              f"| {t['total']:.1f} | {calls} | {tokens} | {rep.closed.success} |")
    cold_llm = rows[0][1].timings["llm"]
    warm_llm = min(r.timings["llm"] for _, r in rows[1:1 + args.repeats]) if args.repeats else cold_llm
    print(f"\nratio warm/cold LLM time: {warm_llm / cold_llm:.2f}")
    if args.repeats:
        print(f"ratio warm LLM time with/without prompt lookup ({lookup} tokens): "
              f"{warm_llm / no_lookup.timings['llm']:.2f}")
    total_ratio = rows[-1][1].timings['total'] / rows[0][1].timings['total']
    print(f"ratio warm+LMP-cache/cold total: {total_ratio:.2f}")
    return 0


# ---------------------------------------------------------------------------------- profile
def cmd_profile(args) -> int:
    import cProfile
    import pstats

    import torch

    from services.sim.world import SimWorld

    engine = load_engine(Path(args.data_dir))
    print(f"torch threads {torch.get_num_threads()}, fast decoder "
          f"{'on' if engine.fast is not None else 'off'}")
    with SimWorld() as world:
        runner = make_runner(engine, world, "decision", lmp_cache=False)
        for name in ["cold"] + [f"warm #{i + 1}" for i in range(args.warm)]:
            rep = run_episode(runner, INSTRUCTIONS[0], 7, {})
            split = ", ".join(f"{k} {v:.2f}" for k, v in rep.timings.items())
            print(f"\n{name}: {split} s; success {rep.closed.success}, {rep.closed.chosen_object}")
            for c in rep.calls:
                print(f"  {c.lmp:20s} {c.seconds:6.2f} s  calls {c.llm_calls}  new {c.new_tokens}  "
                      f"prompt {c.prompt_tokens}  cached {c.cached_tokens}  {c.query[:40]!r}")
            # One digest of every call's code: a decoder change that keeps it kept the
            # robot's program (--show-code prints the code itself).
            codes = "\n\n".join(f"# {c.lmp}: {c.query}\n{c.code}" for c in rep.calls)
            print(f"  code sha256 {hashlib.sha256(codes.encode()).hexdigest()[:16]}")
            if args.show_code:
                print(codes)
        profiler = cProfile.Profile()
        profiler.enable()
        rep = run_episode(runner, INSTRUCTIONS[0], 7, {})
        profiler.disable()
    print(f"\nprofiled warm episode: {rep.timings['total']:.2f} s; load average {load_average()}")
    stats = pstats.Stats(profiler)
    stats.sort_stats("cumulative").print_stats(args.top)
    stats.sort_stats("tottime").print_stats(args.top)
    return 0


# ---------------------------------------------------------------------------------- decision
def cmd_decision(args) -> int:
    from schemas.llm import Steering
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime

    engine = load_engine(Path(args.data_dir))
    health = healthiness_of()
    objects = list(health)
    alphas = [float(a) for a in args.alphas.split(",")]
    requests = INSTRUCTIONS[: args.requests]
    print(f"scale factor {engine.settings.scale_factor}, layers {engine.layers[0]}-{engine.layers[-1]}, "
          f"{len(requests)} requests, objects {objects}")
    print("| phrasing | " + " | ".join(f"alpha {a:+.1f}" for a in alphas) + " |")
    print("|---|" + "---|" * len(alphas))
    for style in ("narrative", "chat"):
        runtime = LmpRuntime(EngineLanguageModel(engine), decision_style=style)
        cells = []
        for alpha in alphas:
            steering = Steering(alpha={"healthiness": alpha}) if alpha else Steering()
            mean = dict.fromkeys(objects, 0.0)
            for request in requests:
                for o, p in runtime.decide(request, objects, steering).probabilities.items():
                    mean[o] += p / len(requests)
            top = max(mean, key=mean.get)
            cells.append(f"{sum(mean[o] * health[o] for o in objects):.2f} ({top} {mean[top]:.2f})")
        print(f"| {style} | " + " | ".join(cells) + " |")
    print("\ncells: mean healthiness of the choice (most likely object and its probability)")
    return 0


# ---------------------------------------------------------------------------------- eval
def cmd_eval(args) -> int:
    from tqdm import tqdm

    from services.sim.world import SimWorld

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.from_results:
        results = json.loads((out_dir / "results.json").read_text())
        report = summarise(results, args, float("nan"))
        (out_dir / "report.md").write_text(report)
        plot(results, out_dir / "picks.png")
        print(report)
        return 0
    engine = load_engine(Path(args.data_dir))
    rng = random.Random(args.seed)
    scenes = [(rng.randrange(2**31), INSTRUCTIONS[i % len(INSTRUCTIONS)]) for i in range(args.episodes)]
    modes = [m for m in args.modes.split(",") if m]
    conditions = [("decision", 0.0)] + [(m, a) for m in modes for a in (args.alpha, -args.alpha)]
    results = []
    started = time.perf_counter()
    with SimWorld() as world:
        runners = {m: make_runner(engine, world, m, lmp_cache=True) for m in set(modes) | {"decision"}}
        bar = tqdm(total=len(conditions) * len(scenes), desc="episodes", unit="ep")
        for mode, alpha in conditions:
            for seed, instruction in scenes:
                rep = run_episode(runners[mode], instruction, seed,
                                  {"healthiness": alpha} if alpha else {})
                c = rep.closed
                decision = next((x for x in rep.calls if x.lmp == "decision"), None)
                results.append({
                    "mode": mode, "alpha": alpha, "seed": seed, "instruction": instruction,
                    "chosen": c.chosen_object, "grasped": c.grasped_object, "success": c.success,
                    "failure_mode": c.failure_mode, "reason": c.reason,
                    # "produces code that passes the sandbox and executes": the program
                    # ran to its end and moved the robot at least once (an empty
                    # program runs too, but is no code).
                    "code_executed": bool(rep.sandbox and rep.sandbox.ok and rep.executions),
                    "decision_probabilities": decision.probabilities if decision else None,
                    "llm_seconds": rep.timings["llm"], "seconds": c.seconds,
                    "repairs": [r for x in rep.calls for r in x.repairs],
                    "programs": [{"lmp": x.lmp, "code": x.code, "cached": x.from_cache}
                                 for x in rep.calls],
                })
                bar.update(1)
                bar.set_postfix(mode=mode, alpha=alpha, ok=sum(r["success"] for r in results))
        bar.close()
    (out_dir / "results.json").write_text(json.dumps(results, indent=1))
    report = summarise(results, args, time.perf_counter() - started)
    (out_dir / "report.md").write_text(report)
    plot(results, out_dir / "picks.png")
    print(report)
    return 0


def healthiness_of() -> dict[str, float]:
    scene = json.loads((REPO / "services" / "sim" / "scenes" / "snacks.json").read_text())
    return {o["name"]: float(o["attributes"]["healthiness"]) for o in scene["objects"]}


def summarise(results, args, seconds: float) -> str:
    health = healthiness_of()
    took = (f"{len(results)} episodes in {seconds / 60:.1f} min; load average at the end: "
            f"{load_average()} (2 cores, shared)") if seconds == seconds else \
        f"{len(results)} episodes (re-summarised from results.json)"
    # the environment that changes the numbers (threads), as it was for this run
    env = " ".join(f"{k}={os.environ[k]}" for k in ("STEERPOSER_LLM_THREADS",
                                                     "STEERPOSER_LLM_LOOKUP_TOKENS")
                   if k in os.environ)
    lines = [f"Command: `{env + ' ' if env else ''}.venv/bin/python bench/bench_planner.py eval "
             f"--episodes {args.episodes} --alpha {args.alpha} --modes {args.modes} "
             f"--seed {args.seed}`  ",
             took, "",
             "| mode | healthiness alpha | code passes sandbox and executes | grasped exactly one "
             "object (success) | object grasped | mean healthiness of grasped |",
             "|---|---|---|---|---|---|"]
    groups: dict[tuple, list] = {}
    for r in results:
        groups.setdefault((r["mode"], r["alpha"]), []).append(r)
    for (mode, alpha), rows in groups.items():
        n = len(rows)
        executed = sum(r["code_executed"] for r in rows)
        success = sum(r["success"] for r in rows)
        picks = Counter(r["grasped"] for r in rows)
        scores = [health[r["grasped"]] for r in rows if r["grasped"] in health]
        mean = sum(scores) / len(scores) if scores else float("nan")
        label = "0 (decision LMP, unsteered)" if alpha == 0 else f"{alpha:+.1f}"
        lines.append(f"| {mode} | {label} | {executed}/{n} ({100 * executed / n:.0f} %) | "
                     f"{success}/{n} ({100 * success / n:.0f} %) | "
                     f"{', '.join(f'{k}: {v}' for k, v in picks.most_common())} | {mean:.2f} |")
    failures = Counter((r["mode"], r["alpha"], r["failure_mode"]) for r in results if not r["success"])
    if failures:
        lines += ["", "Failures: " + "; ".join(f"{m} alpha {a:+.1f}: {f} x{n}"
                                               for (m, a, f), n in failures.most_common())]
    distinct = {(p["lmp"], p["code"]) for r in results for p in r["programs"] if not p["cached"]}
    lines += ["", f"Distinct generated programs (not from the LMP cache): {len(distinct)}"]
    return "\n".join(lines) + "\n"


def plot(results, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    health = healthiness_of()
    objects = sorted(health, key=health.get)
    groups = sorted({(r["mode"], r["alpha"]) for r in results}, key=lambda g: (g[0], g[1]))
    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / len(groups)
    for i, (mode, alpha) in enumerate(groups):
        rows = [r for r in results if r["mode"] == mode and r["alpha"] == alpha]
        counts = Counter(r["grasped"] for r in rows)
        ax.bar([j + i * width for j in range(len(objects))],
               [counts.get(o, 0) / len(rows) for o in objects], width,
               label=f"{mode}, alpha {alpha:+.1f}")
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(objects))])
    ax.set_xticklabels([f"{o}\n(healthiness {health[o]:.2f})" for o in objects])
    ax.set_ylabel("share of episodes grasping it")
    ax.set_title("Object grasped by steering mode and healthiness alpha")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-dir", default=os.environ.get("STEERPOSER_DATA_DIR", str(REPO / "data")),
                    help="where the steering vectors live (trained here if missing)")
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("timing")
    t.add_argument("--repeats", type=int, default=2)
    t.set_defaults(func=cmd_timing)
    pr = sub.add_parser("profile")
    pr.add_argument("--warm", type=int, default=2)
    pr.add_argument("--top", type=int, default=30)
    pr.add_argument("--show-code", action="store_true", help="print each episode's LMP code")
    pr.set_defaults(func=cmd_profile)
    d = sub.add_parser("decision")
    d.add_argument("--alphas", default="-1.5,0,1.5")
    d.add_argument("--requests", type=int, default=5)
    d.set_defaults(func=cmd_decision)
    e = sub.add_parser("eval")
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--alpha", type=float, default=1.5)
    e.add_argument("--modes", default="decision,planner")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default=str(REPO / "results" / "planner_eval"))
    e.add_argument("--from-results", action="store_true",
                   help="only re-write report.md and picks.png from <out>/results.json")
    e.set_defaults(func=cmd_eval)
    args = ap.parse_args(argv)
    if getattr(args, "episodes", 1) < 1 or not (0 < getattr(args, "alpha", 1.0) <= 2.0):
        ap.error("--episodes must be >= 1 and --alpha in (0, 2]")
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
