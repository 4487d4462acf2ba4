
"""Runs episodes through the real system and reads their outcome back from the event log.

Each :class:`~steerposer.eval.plan.RunSpec` becomes a ``TaskRequested`` on the bus (the
same event ``steerposer ask`` publishes) with an episode id ``ev-<tag>-<nnnn>``; the
planner runs it and closes it with ``EpisodeClosed``. Each robot runs one episode at a
time (its planner does anyway, and a per-episode timeout needs a clock that starts when
the episode does); with several robots, each has a thread of its own and their episodes
run side by side.

What goes into runs.parquet is read back from the event log afterwards (``episode_id
like 'ev-<tag>-%'``), not from what this process happened to receive, so the table is
exactly what ``steerposer query`` shows. The live events only say when an episode is over.
"""
from __future__ import annotations

import json
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar, cast

from tqdm import tqdm

from schemas.events import (
    DEFAULT_ROBOT,
    EpisodeClosed,
    ErrorRaised,
    LmpCodeGenerated,
    TaskRequested,
    TrajectoryPlanned,
    parse_event,
)
from steerposer.cli_common import call
from steerposer.eval import failures, plan
from steerposer.eval.plan import RunSpec

SOURCE = "eval"
T = TypeVar("T")


def new_tag(now: datetime | None = None) -> str:
    """A run tag: UTC time to the second plus 4 hex digits (two runs in one second differ)."""
    now = now or datetime.now(UTC)
    return now.strftime("%Y%m%dT%H%M%S") + "-" + secrets.token_hex(2)


def episode_id(tag: str, index: int) -> str:
    return f"ev-{tag}-{index:04d}"


@dataclass
class EpisodeResult:
    spec: RunSpec
    episode_id: str
    closed: EpisodeClosed | None = None
    calls: list[LmpCodeGenerated] = field(default_factory=list)
    trajectories: int = 0
    #: (target object, [[x, y, z], ...]) of each TrajectoryPlanned, in order
    paths: list[tuple[str | None, list[list[float]]]] = field(default_factory=list)
    wall_seconds: float = 0.0
    in_log: bool = False
    error: str | None = None          # "timeout", or the planner's ErrorRaised message
    #: the index of the spec whose episode this run is (:func:`episode_key`): the same
    #: request, table and alpha override asked for another user; None: its own episode
    copy_of: int | None = None


def episode_key(spec: RunSpec) -> tuple | None:
    """What decides an episode that the asking user has no part in, or None.

    With an alpha override (the sweep, the users' unsteered and prompt-only conditions)
    the planner steers with the override alone, so two specs with the same request,
    scene, scene seed and override are one episode whoever asks: the users' unsteered
    condition is ten episodes for six users. Without one (steered), the user's own
    learned alpha decides, and the episode is theirs."""
    if spec.alpha_override is None:
        return None
    return (spec.instruction, spec.scene, spec.scene_seed,
            json.dumps(spec.alpha_override, sort_keys=True))


class _Collector:
    """Live events of this run's episodes (by episode id), filled on the bus's thread;
    :meth:`wait` is what each robot's runner thread blocks on."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.closed: dict[str, EpisodeClosed | ErrorRaised] = {}
        self.changed = threading.Condition()

    def __call__(self, event) -> None:
        eid = getattr(event, "episode_id", None) or ""
        if not eid.startswith(self.prefix):
            return
        if isinstance(event, (EpisodeClosed, ErrorRaised)):
            with self.changed:
                if eid in self.closed:
                    return            # a durable publisher may deliver twice
                self.closed[eid] = event
                self.changed.notify_all()

    def wait(self, eid: str, timeout: float) -> EpisodeClosed | ErrorRaised | None:
        with self.changed:
            self.changed.wait_for(lambda: eid in self.closed, timeout=timeout)
            return self.closed.get(eid)


class RunStopped(Exception):
    """A runner thread's episode was given up: the run was interrupted (Ctrl-C)."""


class EvalRunner:
    """Runs specs as episodes, one at a time per robot. With several robots (``robots``:
    the robot ids whose planner and sim run) their episodes run side by side, each on
    its own thread; the results come back in the specs' order either way."""

    def __init__(self, bus, tag: str, *, episode_timeout: float = 900.0, progress: bool = True,
                 max_consecutive_timeouts: int = 2, robots: list[str] | None = None,
                 share_episodes: bool = True):
        if episode_timeout <= 0:
            raise ValueError("episode_timeout must be positive")
        self.bus = bus
        self.tag = tag
        self.episode_timeout = episode_timeout
        self.progress = progress
        self.max_consecutive_timeouts = max_consecutive_timeouts
        self.robots = list(robots) if robots else [DEFAULT_ROBOT]
        #: run the specs of one :func:`episode_key` once (each gets the episode's result)
        self.share_episodes = share_episodes
        self.collector = _Collector(f"ev-{tag}-")
        self.aborted: str | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        # Subscribe before the first publish: pub/sub reaches live subscribers only.
        bus.subscribe([EpisodeClosed, ErrorRaised], self.collector)
        time.sleep(0.3)

    def shared(self, specs: list[RunSpec]) -> tuple[list[tuple[int, RunSpec]], dict[int, int]]:
        """(the specs to run, with their positions; position -> position of the run whose
        episode it shares). Without ``share_episodes`` every spec runs."""
        first: dict[tuple, int] = {}
        todo: list[tuple[int, RunSpec]] = []
        copies: dict[int, int] = {}
        for position, spec in enumerate(specs):
            key = episode_key(spec) if self.share_episodes else None
            if key is not None and key in first:
                copies[position] = first[key]
                continue
            if key is not None:
                first[key] = position
            todo.append((position, spec))
        return todo, copies

    def run(self, specs: list[RunSpec], desc: str) -> list[EpisodeResult]:
        """Run ``specs`` and return a result for each (in their order) that ran, or that
        shares the episode of one that ran (:func:`episode_key`)."""
        done: dict[int, EpisodeResult] = {}     # position in specs -> result
        tally = {"timeouts": 0, "ok": 0}
        todo, copies = self.shared(specs)
        bar = tqdm(total=len(todo), desc=desc, unit="episode", disable=not self.progress,
                   dynamic_ncols=True)

        def one(item: tuple[int, RunSpec], robot: str) -> None:
            position, spec = item
            result = self.run_one(spec, robot)
            with self._lock:
                done[position] = result
                self._tally(result, spec, tally)
                closed = result.closed
                bar.update(1)
                bar.set_postfix_str(
                    f"ok {tally['ok']}/{len(done)}, last "
                    f"{(closed.grasped_object if closed else None) or '-'} "
                    f"({result.wall_seconds:.0f}s)")

        if not self.on_each_robot(todo, one, "eval"):
            # keep what ran: the caller reads it back and writes a partial report; the
            # episodes in flight are not waited for
            with self._lock:
                self.aborted = (f"interrupted (Ctrl-C) after {len(done)} of {len(todo)} "
                                f"{desc} episodes")
        bar.close()
        with self._lock:
            for position, source in copies.items():
                if source in done:
                    done[position] = replace(done[source], spec=specs[position],
                                             copy_of=specs[source].index)
            return [done[k] for k in sorted(done)]

    def on_each_robot(self, items: Iterable[T], work: Callable[[T, str], None],
                      name: str) -> bool:
        """``work(item, robot)`` for each of ``items``: every robot has a thread that takes
        the next item when it is done with one, until none are left or the run is aborted
        or stopped. False: a Ctrl-C came first; the threads are told to stop
        (:meth:`stop`) and not waited for. An error in one thread stops the others too and
        is raised here."""
        todo = iter(items)
        errors: list[BaseException] = []
        none_left = object()

        def take() -> object:
            with self._lock:
                if self.aborted or self._stop.is_set():
                    return none_left
                return next(todo, none_left)

        def robot_loop(robot: str) -> None:
            try:
                while (item := take()) is not none_left:
                    work(cast(T, item), robot)
            except RunStopped:
                pass
            except BaseException as e:   # raised in the caller's thread, below
                errors.append(e)
                self.stop()

        threads = [threading.Thread(target=robot_loop, args=(robot,), daemon=True,
                                    name=f"{name}-{robot}") for robot in self.robots]
        for t in threads:
            t.start()
        try:
            for t in threads:
                while t.is_alive():
                    t.join(timeout=0.5)   # a timed join lets the Ctrl-C in
        except KeyboardInterrupt:
            self.stop()
            return False
        if errors:
            raise errors[0]
        return True

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        """Give up the episodes in flight (their threads raise :class:`RunStopped`) and
        start no more."""
        self._stop.set()

    def _tally(self, result: EpisodeResult, spec: RunSpec, tally: dict[str, int]) -> None:
        """Count the finished episode; set :attr:`aborted` when the run cannot go on."""
        if result.error == "timeout":
            tally["timeouts"] += 1
            if not self.bus.is_alive("planner", timeout=1.0):
                self.aborted = "the planner is not alive any more"
            elif tally["timeouts"] >= self.max_consecutive_timeouts:
                self.aborted = (f"{tally['timeouts']} episodes in a row did not close within "
                                f"{self.episode_timeout:g} s")
        else:
            tally["timeouts"] = 0
        closed = result.closed
        if (closed and closed.failure_mode == "error" and spec.scene not in plan.SCENES
                and "scene" in (closed.reason or "").lower()):
            self.aborted = (f"the sim could not load scene {spec.scene!r} ({closed.reason}); "
                            "it reads user scenes from its own <data_dir>/scenes/: run the "
                            "eval with the services' STEERPOSER_DATA_DIR, or --scene-order fixed")
        tally["ok"] += bool(closed and closed.success)

    def run_one(self, spec: RunSpec, robot: str | None = None) -> EpisodeResult:
        """Run ``spec`` on ``robot`` (the first of :attr:`robots` by default) and wait for
        it to close (or time out)."""
        eid = episode_id(self.tag, spec.index)
        task = TaskRequested(source=SOURCE, episode_id=eid, user_id=spec.user_id,
                             robot_id=robot or self.robots[0],
                             instruction=spec.instruction, alpha_override=spec.alpha_override,
                             scene_seed=spec.scene_seed, scene=spec.scene)
        result = EpisodeResult(spec=spec, episode_id=eid)
        started = time.monotonic()
        self.bus.publish(task)
        deadline = started + self.episode_timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                result.error = "timeout"
                break
            if self._stop.is_set():
                raise RunStopped(eid)
            event = self.collector.wait(eid, timeout=min(left, 0.5))
            if event is None:
                continue
            if isinstance(event, EpisodeClosed):
                result.closed = event
            else:
                result.error = f"{event.code}: {event.message}"
            break
        result.wall_seconds = time.monotonic() - started
        return result

    # ------------------------------------------------------------------ the log's view
    def read_back(self, results: list[EpisodeResult], wait: float = 60.0) -> None:
        """Replace each result's events by the event log's copy (see :func:`read_back`)."""
        if not self.bus.flush(timeout=30):
            raise RuntimeError(f"{self.bus.pending} task(s) not acknowledged by event_log")
        read_back(self.bus, self.tag, results, wait)


def read_back(bus, tag: str, results: list[EpisodeResult], wait: float = 60.0) -> None:
    """Fill each result with the event log's copy of its episode (EpisodeClosed, the LMP
    calls, the planned paths); ``in_log`` says which episodes the log has. Waits (up to
    ``wait`` s) for the planner's events of the closed episodes to land."""
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest

    want = {r.episode_id for r in results if r.closed is not None}
    prefix = f"ev-{tag}-"
    deadline = time.monotonic() + wait
    while True:
        rows = call(bus, QUERY_KEY, QueryRequest(sql=(
            "select episode_id from events where type = 'episode_closed' and "
            f"episode_id like '{prefix}%'"), max_rows=1_000_000), QueryReply).rows
        have = {r[0] for r in rows}
        if want <= have or time.monotonic() > deadline:
            break
        time.sleep(1.0)
    reply = call(bus, QUERY_KEY, QueryRequest(sql=(
        "select payload from events where episode_id like "
        f"'{prefix}%' and type in ('episode_closed', 'lmp_code_generated', "
        "'trajectory_planned') order by seq"), max_rows=1_000_000), QueryReply, timeout=120)
    closed: dict[str, EpisodeClosed] = {}
    calls: dict[str, list[LmpCodeGenerated]] = {}
    plans: dict[str, list] = {}
    for (payload,) in reply.rows:
        event = parse_event(payload)
        if isinstance(event, EpisodeClosed):
            closed.setdefault(event.episode_id, event)
        elif isinstance(event, LmpCodeGenerated):
            calls.setdefault(event.episode_id, []).append(event)
        elif isinstance(event, TrajectoryPlanned):
            plans.setdefault(event.episode_id, []).append(
                (event.target_object, [list(w.position) for w in event.waypoints]))
    for r in results:
        if r.episode_id in closed:
            r.closed = closed[r.episode_id]
            r.in_log = True
            r.error = None
        r.calls = calls.get(r.episode_id, [])
        r.paths = plans.get(r.episode_id, [])
        r.trajectories = len(r.paths)


# ---------------------------------------------------------------------------------- files
def write_episodes(results: list[EpisodeResult], path: Path) -> Path:
    """episodes.jsonl: each run's spec and its events as read from the log, so a report
    can be rebuilt (and its runs re-classified) without the services."""
    tmp = path.with_suffix(".jsonl.tmp")
    with tmp.open("w", encoding="utf-8") as f:
        for r in results:
            f.write(json.dumps({
                "spec": asdict(r.spec), "episode_id": r.episode_id,
                "closed": json.loads(r.closed.model_dump_json()) if r.closed else None,
                "calls": [json.loads(c.model_dump_json()) for c in r.calls],
                "paths": [[t, pts] for t, pts in r.paths], "wall_seconds": r.wall_seconds,
                "in_log": r.in_log, "error": r.error, "copy_of": r.copy_of}) + "\n")
    tmp.replace(path)
    return path


def read_episodes(path: Path) -> list[EpisodeResult]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        d = json.loads(line)
        # the file holds what EpisodeResult held: its EpisodeClosed and LMP calls
        closed = cast(EpisodeClosed, parse_event(d["closed"])) if d["closed"] else None
        calls = [cast(LmpCodeGenerated, parse_event(c)) for c in d["calls"]]
        paths = [(t, pts) for t, pts in d["paths"]]
        out.append(EpisodeResult(spec=RunSpec(**d["spec"]), episode_id=d["episode_id"],
                                 closed=closed, calls=calls,
                                 trajectories=len(paths), paths=paths,
                                 wall_seconds=d["wall_seconds"], in_log=d["in_log"],
                                 error=d["error"], copy_of=d.get("copy_of")))
    return out


def results_from_rows(rows: list[dict]) -> list[EpisodeResult]:
    """Empty results (specs and episode ids only) for the rows of a runs.parquet: to be
    filled again from the event log with :func:`read_back`."""
    names = {f for f in RunSpec.__dataclass_fields__ if f != "extra"}
    out = []
    for row in rows:
        spec = {k: row[k] for k in names if k in row}
        if spec.get("alpha_override") is not None:
            spec["alpha_override"] = json.loads(spec["alpha_override"])
        out.append(EpisodeResult(spec=RunSpec(**spec), episode_id=row["episode_id"],
                                 wall_seconds=row["wall_seconds"],
                                 error="timeout" if row["failure_class"] == "timeout" else None,
                                 copy_of=row.get("copy_of")))
    return out


# ---------------------------------------------------------------------------------- rows
def to_row(result: EpisodeResult, tag: str, where: plan.EvalScene,
           lexicon: frozenset[str]) -> dict:
    """One row of runs.parquet. ``where``: the scene the run is in (its concept, the
    options' values). *delivered* is what the user got: the object brought, or for a
    put-into task the receptacle the object came to rest in."""
    spec, closed = result.spec, result.closed
    row = spec.as_row()
    target = spec.target
    chosen = closed.chosen_object if closed else None
    grasped = closed.grasped_object if closed else None
    delivered = ((closed.placed_in if closed.task_kind == "put_into" else grasped)
                 if closed else None)
    health = where.values
    scene_names = list(where.objects)
    ok = bool(closed and closed.success)
    alpha = closed.alpha if closed else None
    signals = failures.code_signals(result.calls, scene_names, lexicon) if result.calls else \
        {"code_or": None, "code_repeat": None, "code_foreign_object": None}
    repairs = failures.repair_signals(result.calls)
    steered = sorted({c.lmp for c in result.calls if any(v != 0 for v in c.steering.values())})
    prompts = sorted({c.prompt_id for c in result.calls})
    failure_class = failures.classify(closed, result.calls, target, scene_names, lexicon)
    # the order the sim listed the objects in (seed-dependent): from the episode itself
    listed = list(closed.objects) if closed and closed.objects else \
        [o for o in spec.object_order.split(",") if o]
    # first-listed among the decision's options: a put-into lists the bottle too, and a
    # tool that cannot do the job is no option
    options_listed = [o for o in listed if o in where.values] or listed
    row.update({
        "run_tag": tag,
        "episode_id": result.episode_id,
        "base_scene": where.name,
        "concept": where.concept,
        "object_order": ",".join(listed),
        "first_listed": options_listed[0] if options_listed else None,
        "chose_first_listed": (chosen == options_listed[0] if chosen and options_listed
                               else None),
        "phrasing_set": plan.heldout.PHRASING_SET,
        "alpha_used": (alpha or {}).get(where.concept) if closed else None,
        "alpha_json": json.dumps(alpha, sort_keys=True) if alpha is not None else None,
        "chosen_object": chosen,
        "grasped_object": grasped,
        "delivered": delivered,
        "success": ok,
        "compliant": None if target is None else (ok and delivered == target),
        "chose_target": None if target is None else chosen == target,
        "chosen_value": health.get(chosen) if chosen else None,
        "failed": failures.is_failed(closed, target),
        "failure_class": failure_class,
        "planner_failure_mode": closed.failure_mode if closed else None,
        "reason": (closed.reason if closed else result.error),
        "robot_id": closed.robot_id if closed else None,
        "seconds": closed.seconds if closed else None,
        "wall_seconds": result.wall_seconds,
        "n_lmp_calls": len(result.calls),
        "decision_lmp": any(c.lmp == "decision" for c in result.calls),
        "steered_lmps": ",".join(steered),
        "prompt_ids": ",".join(prompts),
        "n_trajectories": result.trajectories,
        **signals,
        "repairs_recorded": repairs is not None,
        **{f"repairs_{k}": (repairs or {}).get(k) if repairs is not None else None
           for k in failures.REPAIR_KINDS},
        "in_log": result.in_log,
        "copy_of": result.copy_of,
        "closed_at": closed.ts.isoformat() if closed else None,
        "recording": closed.recording if closed else None,
    })
    return row
