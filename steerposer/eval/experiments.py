"""One evaluation run, start to finish: plan, check the held-out split, bring the system
up, run the episodes, read them back from the log, write the results folder."""
from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from spine.errors import RequestFailed, Unavailable
from steerposer.cli_common import connect, require_alive
from steerposer.cli_errors import CliError
from steerposer.eval import failures, heldout, plan, report, stack, table2
from steerposer.eval.loop import LOOP_TASTES, check_favourites
from steerposer.eval.runner import (
    EvalRunner,
    new_tag,
    read_back,
    read_episodes,
    results_from_rows,
    to_row,
    write_episodes,
)
from steerposer.stack import ready_robots

REPO = Path(__file__).resolve().parents[2]
KINDS = ("sweep", "users", "loop", "table2")


@dataclass
class EvalConfig:
    experiments: tuple[str, ...]             # of KINDS
    verb: str                                # the CLI verb, for the reproduce command
    runs: int = 10
    seed: int = 0
    quick: bool = False
    alphas: tuple[float, ...] = plan.SWEEP_ALPHAS
    users: tuple[str, ...] = field(default_factory=plan.default_users)
    #: the closed loop: rated episodes per new user, then asks counted
    loop_train: int = 5
    loop_test: int = 10
    loop_favourites: tuple[str, ...] = ()
    n_phrasings: int | None = None
    out: Path | None = None
    start: bool = True
    steering_mode: str | None = None
    scene_order: str = "fixed"
    #: the scene the experiments run in (plan.SCENES); its task's concept is steered
    scene: str = plan.SCENE
    episode_timeout: float = 900.0
    startup_timeout: float = 1800.0
    progress: bool = True
    #: robots the eval starts when it starts the sim and planner (episodes run side by
    #: side, one per robot; None: :func:`default_robots`); a stack already running is
    #: used with the robots it has
    robots: int | None = None
    #: one episode for the runs that only differ by who asks (runner.episode_key)
    share_episodes: bool = True

    def command(self) -> str:
        """The command that reproduces this run (its results go to a new folder)."""
        parts = ["steerposer", "eval", self.verb]
        if self.scene != plan.SCENE:
            parts += ["--scene", self.scene]
        if self.quick:
            parts.append("--quick")
        else:
            parts += ["--runs", str(self.runs)]
        parts += ["--seed", str(self.seed)]
        if tuple(self.alphas) != plan.SWEEP_ALPHAS and "sweep" in self.experiments:
            parts += ["--alphas", ",".join(f"{a:g}" for a in self.alphas)]
        if (tuple(self.users) != plan.default_users(self.scene)
                and {"users", "table2"} & set(self.experiments)):
            parts += ["--users", ",".join(self.users)]
        if self.n_phrasings and not self.quick:
            parts += ["--phrasings", str(self.n_phrasings)]
        if self.steering_mode:
            parts += ["--steering-mode", self.steering_mode]
        if "loop" in self.experiments and not self.quick and (self.loop_train, self.loop_test) != (5, 10):
            parts += ["--loop-train", str(self.loop_train), "--loop-test", str(self.loop_test)]
        if "loop" in self.experiments and self.loop_favourites not in (
                (), tuple(LOOP_TASTES[self.scene])):
            parts += ["--loop-favourites", ",".join(self.loop_favourites)]
        if self.scene_order != "fixed":
            parts += ["--scene-order", self.scene_order]
        if not self.share_episodes:
            parts.append("--no-shared-episodes")
        return " ".join(shlex.quote(p) for p in parts)


def default_robots() -> int:
    """Two robots where there are two cores or more: an episode that needs no model call
    keeps one core busy (the sim, the planner and its sandbox take turns), so a second
    robot nearly doubles what the eval gets done (docs/benchmarks.md, "eval on two
    robots")."""
    return 2 if (os.cpu_count() or 1) >= 2 else 1


QUICK_RUNS = 2          # 7 alphas x 2 + 3 users x 3 conditions x 2 = 32 episodes
QUICK_PHRASINGS = 2


def _git() -> tuple[str | None, bool]:
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, text=True,
                                capture_output=True, timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain"], cwd=REPO, text=True,
                                    capture_output=True, timeout=10).stdout.strip())
        return commit, dirty
    except (OSError, subprocess.SubprocessError):
        return None, False


def _machine() -> str:
    try:
        load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        load = "n/a"
    return (f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
            f"load average at start {load}")


def default_out(now: datetime) -> Path:
    return Path("results") / now.strftime("%Y%m%d-%H%M%S")


def run(config: EvalConfig) -> tuple[Path, dict]:
    unknown = [k for k in config.experiments if k not in KINDS]
    if unknown:
        raise ValueError(f"unknown experiment(s) {unknown}; known: {list(KINDS)}")
    started = datetime.now(UTC)
    t0 = time.monotonic()
    tag = new_tag(started)
    out = config.out or default_out(started)
    if out.exists() and any(out.iterdir()):
        raise CliError(f"{out} exists and is not empty; choose another --out", 2)
    try:
        # checked before anything runs (or a results folder is made): the loop comes last
        check_favourites(config.scene, config.loop_favourites)
    except ValueError as e:
        raise CliError(str(e), 2) from None
    out.mkdir(parents=True, exist_ok=True)

    runs = QUICK_RUNS if config.quick else config.runs
    n_phrasings = QUICK_PHRASINGS if config.quick else config.n_phrasings
    specs: list[plan.RunSpec] = []
    try:
        where = plan.eval_scene(config.scene)
        if "sweep" in config.experiments:
            specs += plan.sweep_plan(runs, config.seed, config.alphas, n_phrasings,
                                     order=config.scene_order, scene=config.scene)
        if "users" in config.experiments and config.users:
            specs += plan.users_plan(runs, config.seed, config.users, n_phrasings=n_phrasings,
                                     start_index=len(specs), order=config.scene_order,
                                     scene=config.scene)
        phrasings = heldout.phrasings(n_phrasings, config.scene)[:runs]
    except ValueError as e:
        raise CliError(str(e), 2) from None
    concept = where.concept
    # run r uses phrasing r mod P: with fewer runs than phrasings only the first ones occur
    seeds = heldout.scene_seeds(config.seed, runs) if specs else []
    violations = heldout.check_held_out(REPO, phrasings if specs else [], seeds)
    if violations:
        raise CliError("the evaluation set is not held out any more: "
                       + "; ".join(str(v) for v in violations[:5]), 1)

    needed: list[str] = []
    for kind in config.experiments:
        needed += stack.NEEDS[kind]
    meta = {
        "title": "SteerPoser evaluation" + (" (quick)" if config.quick else ""),
        "tag": tag, "command": config.command(), "experiments": list(config.experiments),
        "started": started.strftime("%Y-%m-%d %H:%M:%S"), "seed": config.seed, "runs": runs,
        "quick": config.quick, "alphas": list(config.alphas), "users": list(config.users),
        "phrasing_set": heldout.SCENE_PHRASING_SETS.get(config.scene, heldout.PHRASING_SET),
        "phrasings": phrasings, "scene_seeds": seeds,
        "scene": config.scene, "concept": concept,
        "seed_range": list(heldout.SEED_RANGE), "heldout_violations": [],
        "heldout_files_checked": len(heldout.project_files(REPO)),
        "episode_timeout": config.episode_timeout, "machine": _machine(),
        "scene_order": config.scene_order,
    }
    meta["git_commit"], meta["git_dirty"] = _git()
    results = []
    doc = None
    runner = None
    loop_doc = None
    loop_failed = None

    if specs and config.scene_order == "rotate":
        # the rotated copies of the scene, where the sim finds user scenes
        from spine.settings import CommonSettings
        plan.write_scene_variants(CommonSettings().data_dir, config.scene)
    with stack.ServiceStack(needed, start=config.start, steering_mode=config.steering_mode,
                            log_path=out / "services.log",
                            robots=config.robots or default_robots(),
                            startup_timeout=config.startup_timeout), connect("eval") as bus:
        robots = ready_robots(bus) if "planner" in needed else []
        if "planner" in needed:
            if not robots:
                raise CliError("no robot has both its sim and its planner running "
                               "(`steerposer status` lists them)", 1)
            stack.say(f"episodes run on {len(robots)} robot{'s' if len(robots) > 1 else ''} "
                      f"({', '.join(robots)})")
        meta["robots"] = robots
        work_before = stack.llm_work(bus)
        vreply, vector = stack.ensure_vector(bus, concept)
        meta.update(model_id=vreply.model_id, vector_id=vector.vector_id,
                    steering_layers=list(vector.steering_layers))
        if "users" in config.experiments:
            learned = stack.ensure_user_alphas(bus, list(config.users), concept,
                                               vector.vector_id)
            meta["user_alphas"] = {
                u: json.loads(learned[u].model_dump_json(
                    include={"alpha", "n_ratings", "relevant", "vector_id", "method", "text_alpha",
                             "text_level", "reference_object"}))
                for u in config.users}
        if specs:
            runner = EvalRunner(bus, tag, episode_timeout=config.episode_timeout,
                                progress=config.progress, robots=robots,
                                share_episodes=config.share_episodes)
            for kind in ("sweep", "users"):
                batch = [s for s in specs if s.experiment == kind]
                if batch and not runner.aborted:
                    todo, copies = runner.shared(batch)
                    stack.say(f"{kind}: {len(batch)} runs" + (
                        f", {len(todo)} episodes ({len(copies)} runs are another user's "
                        "episode: the same request, table and alpha override)"
                        if copies else ""))
                    results += runner.run(batch, kind)
            runner.read_back(results)
        if "loop" in config.experiments and not (runner and runner.aborted):
            from steerposer.eval import loop as closed_loop

            train, test = ((2, 4) if config.quick else (config.loop_train, config.loop_test))
            favourites = config.loop_favourites or tuple(LOOP_TASTES[config.scene])
            stack.say(f"loop: {len(favourites)} new users x ({train} rated + "
                      f"{test} counted) episodes")
            try:
                loop_users, loop_failed = closed_loop.run_loop(
                    bus, tag, favourites=favourites, train=train, test=test, seed=config.seed,
                    episode_timeout=config.episode_timeout, progress=config.progress,
                    say=stack.say, scene=config.scene, robots=robots)
                loop_doc = closed_loop.to_json(loop_users, train, test)
            except (RequestFailed, Unavailable, TimeoutError) as e:
                # the sweep's and users' episodes are kept: the report says what stopped
                loop_failed = f"the loop experiment stopped: {e}"
                stack.say(loop_failed)
        if "table2" in config.experiments:
            stack.say("Table II / Fig. 7 / Fig. 8: reading the calibrator, the vectors "
                      "and the projections in the log")
            doc = table2.to_json(table2.collect(bus, list(config.users), concept))
        meta["llm_work"] = stack.llm_work_between(work_before, stack.llm_work(bus))
    meta["aborted"] = (runner.aborted if runner else None) or loop_failed
    meta["finished"] = datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S")
    meta["wall_seconds"] = time.monotonic() - t0

    lexicon = failures.object_lexicon(REPO)
    rows = [to_row(r, tag, where, lexicon) for r in results]
    if rows:
        report.write_runs(rows, out / "runs.parquet")
    (out / "meta.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")
    if doc is not None:
        (out / "table2.json").write_text(json.dumps(doc), encoding="utf-8")
    if loop_doc is not None:
        (out / "loop.json").write_text(json.dumps(loop_doc, indent=1), encoding="utf-8")
    if results:
        write_episodes(results, out / "episodes.jsonl")
    paths = report.paths_doc(results)
    if paths:
        (out / "trajectories.json").write_text(json.dumps(paths), encoding="utf-8")
    summary = report.build(out, rows, meta, doc, paths=paths, loop_doc=loop_doc)
    return out, summary


def rebuild(src: Path, out: Path | None = None, *, from_log: bool = False,
            img_dir: Path | None = None, img_prefix: str = "img/", report_name: str = "report.md",
            write_data: bool = True) -> tuple[Path, dict]:
    """Rebuild the report of a results folder without running anything.

    The runs are re-derived (and re-classified with the current code) from the folder's
    episodes.jsonl, or with ``from_log`` from the running event log (the run's episodes
    are ``ev-<tag>-*``); a folder with neither keeps the rows of its runs.parquet.
    ``write_data``: also write the re-derived runs.parquet / episodes.jsonl into ``out``.
    """
    if not (src / "meta.json").is_file():
        raise CliError(f"{src} is not a results folder (no meta.json)", 2)
    meta = json.loads((src / "meta.json").read_text())
    out = out or src
    out.mkdir(parents=True, exist_ok=True)
    results = None
    if from_log:

        if not (src / "runs.parquet").is_file():
            raise CliError(f"{src} has no runs.parquet: nothing to look up in the log", 2)
        results = results_from_rows(report.read_runs(src / "runs.parquet"))
        with connect("eval", durable=False) as bus:
            require_alive(bus, "event_log")
            read_back(bus, meta["tag"], results, wait=5.0)
    elif (src / "episodes.jsonl").is_file():
        results = read_episodes(src / "episodes.jsonl")
    if results is not None:
        where = plan.eval_scene(meta.get("scene", plan.SCENE))
        lexicon = failures.object_lexicon(REPO)
        rows = [to_row(r, meta["tag"], where, lexicon) for r in results]
        paths: dict | None = report.paths_doc(results)
        if write_data:
            report.write_runs(rows, out / "runs.parquet")
            write_episodes(results, out / "episodes.jsonl")
            if paths:
                (out / "trajectories.json").write_text(json.dumps(paths), encoding="utf-8")
    else:
        rows = report.read_runs(src / "runs.parquet") if (src / "runs.parquet").is_file() else []
        paths = (json.loads((src / "trajectories.json").read_text())
                 if (src / "trajectories.json").is_file() else None)
    doc = json.loads((src / "table2.json").read_text()) if (src / "table2.json").is_file() else None
    loop_doc = (json.loads((src / "loop.json").read_text())
                if (src / "loop.json").is_file() else None)
    if write_data and out != src:
        (out / "meta.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")
        if doc is not None:
            (out / "table2.json").write_text(json.dumps(doc), encoding="utf-8")
        if loop_doc is not None:
            (out / "loop.json").write_text(json.dumps(loop_doc, indent=1), encoding="utf-8")
    return out, report.build(out, rows, meta, doc, paths=paths, img_dir=img_dir,
                             img_prefix=img_prefix, report_name=report_name,
                             loop_doc=loop_doc)
