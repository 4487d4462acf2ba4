"""The ``steerposer`` command line.

The spine's verbs live here (``up``, ``status``, ``query``, ``replay``); each other area
adds its verbs in ``steerposer/commands/<area>.py`` with ``register(subparsers)``, loaded
automatically. A verb returns an exit code or raises :class:`CliError`; argparse's own
errors exit with 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import pkgutil
import signal
import sys
import time
from contextlib import suppress
from datetime import UTC, datetime

from pydantic import ValidationError

import steerposer.commands as commands
from schemas.events import EVENT_TYPES, describe_validation_error, parse_event
from schemas.llm import KEY_STATUS as LLM_STATUS_KEY
from schemas.llm import LlmStatus, LlmStatusRequest
from schemas.log import (
    QUERY_KEY,
    REPLAY_KEY,
    STATUS_KEY,
    LogStatus,
    QueryReply,
    QueryRequest,
    ReplayChunk,
    ReplayRequest,
    StatusRequest,
)
from schemas.supervisor import KEY_UP_STATUS, UpStatusReply, UpStatusRequest
from spine.errors import BusError, RequestFailed, Unavailable
from spine.router import router_answers
from steerposer.cli_args import between, name, non_empty, positive_seconds
from steerposer.cli_common import (
    ROBOT_SERVICES,
    SERVICES,
    call,
    common_settings,
    connect,
    open_bus,
    print_json,
    print_table,
    require_alive,
    robot_id,
    robot_states,
    service_exists,
    service_module,
)
from steerposer.cli_errors import CliError
from steerposer.supervisor import Supervisor


# --------------------------------------------------------------------------------------
# up / status
# --------------------------------------------------------------------------------------
def fleet_environment(service: str, robots: int, environ) -> dict[str, str] | None:
    """The environment llm_steer starts with beside several robots, None: the caller's.

    One robot's sim and planner wait while the model computes, so torch's threads spin
    between kernels (llm_steer's ``omp_spin_count``). Beside a fleet they compete with
    the other robots' sims and planners, and spinning threads then lose the cores to
    them: a generate took 2x as long as with sleeping threads while one core was busy
    (docs/benchmarks.md, "OpenMP threads"). A value the user set stays."""
    if service != "llm_steer" or robots <= 1 or "STEERPOSER_LLM_OMP_SPIN_COUNT" in environ:
        return None
    return {**environ, "STEERPOSER_LLM_OMP_SPIN_COUNT": "0"}


def cmd_up(args: argparse.Namespace) -> int:
    settings = common_settings()   # a malformed STEERPOSER_* variable: before any start
    wanted = args.only or [s for s in SERVICES if s not in (args.without or [])]
    unknown = [s for s in wanted if s not in SERVICES]
    if unknown:
        raise CliError(f"unknown service(s) {unknown}; known: {SERVICES}", 2)
    robots = ([settings.robot_id] if args.robots == 1
              else [f"r{k}" for k in range(1, args.robots + 1)])
    sup = Supervisor()
    if not router_answers(settings.zenoh_router):
        print(f"up: starting a Zenoh router on {settings.zenoh_router}", flush=True)
        sup.start("router", [sys.executable, "-m", "spine.router"])
        for _ in range(50):
            if router_answers(settings.zenoh_router):
                break
            time.sleep(0.1)
        else:
            sup.stop()
            raise CliError(f"the router did not come up on {settings.zenoh_router}", 1)
    missing = []
    for service in wanted:
        if not service_exists(service):
            missing.append(service)
            continue
        argv = [sys.executable, "-m", service_module(service)]
        if service not in ROBOT_SERVICES:
            print(f"up: starting {service} (python -m {service_module(service)})", flush=True)
            env = fleet_environment(service, len(robots), os.environ)
            if env is not None:
                print(f"up: {service} of a fleet: torch's threads sleep between kernels "
                      "(STEERPOSER_LLM_OMP_SPIN_COUNT=0: the robots' sims and planners share "
                      "the cores)", flush=True)
            sup.start(service, argv, env=env)
            continue
        for robot in robots:   # each robot: its own sim and planner
            label = service if len(robots) == 1 else f"{service}-{robot}"
            print(f"up: starting {label} of robot {robot} (STEERPOSER_ROBOT_ID={robot} "
                  f"python -m {service_module(service)})", flush=True)
            sup.start(label, argv, env={**os.environ, "STEERPOSER_ROBOT_ID": robot})
    if missing:
        print(f"up: not built yet, not started: {', '.join(missing)}", flush=True)
    print(f"up: data in {settings.data_dir.resolve()}; a service that exits is restarted; "
          "Ctrl-C stops everything", flush=True)

    stopping = False

    def stop(*_):
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    bus = None
    try:
        # `steerposer status` asks this for restarts (optional: up works without it)
        bus = open_bus("up", durable=False)
        bus.serve(KEY_UP_STATUS, UpStatusRequest, lambda _req: sup.status())
    except CliError as e:
        print(f"up: restarts will not show in `steerposer status` ({e})", file=sys.stderr)
    try:
        while not stopping:
            sup.poll()
            time.sleep(0.3)
    finally:
        if bus is not None:
            bus.close()
        # services first (the reverse of their start), the router last
        sup.stop(order=list(reversed([i.name for i in sup.items])))
        print("up: stopped", flush=True)
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    try:
        bus = open_bus(durable=False)
    except CliError as e:
        if not args.json:
            raise
        # scripts parse stdout: the same shape, with every service down
        print_json({"services": {s: "down" if service_exists(s) else "not built"
                                 for s in SERVICES}, "robots": {}, "event_log": None,
                    "llm_steer": None, "up": None, "error": str(e)})
        return 1
    try:
        alive = bus.alive_services(timeout=args.timeout)
        robots = bus.robots(timeout=args.timeout)
        states = robot_states(bus, [r for r, roles in robots.items() if "planner" in roles])
        log_status = None
        if "event_log" in alive:
            with suppress(CliError):
                log_status = call(bus, STATUS_KEY, StatusRequest(), LogStatus, timeout=5)
        llm_status = None
        if "llm_steer" in alive:
            with suppress(CliError):
                llm_status = call(bus, LLM_STATUS_KEY, LlmStatusRequest(), LlmStatus, timeout=5)
        supervised = _up_status(bus)
    finally:
        bus.close()
    rows = [[s, "alive" if s in alive else ("down" if service_exists(s) else "not built")]
            for s in SERVICES]
    rows += [[s, "alive"] for s in alive if s not in SERVICES]
    by_name = {p.name: p for p in supervised.processes} if supervised else {}
    # each robot's processes under `up --robots N` (sim-r2, planner-r2, ...)
    rows += [[n, "supervised"] for n in by_name
             if n != "router" and n not in {r[0] for r in rows}]
    robot_rows = {r: {"sim": "alive" if "sim" in roles else "down",
                      "planner": "alive" if "planner" in roles else "down",
                      "doing": _doing(states.get(r), "planner" in roles),
                      "state": states[r].model_dump() if states.get(r) else None}
                  for r, roles in robots.items()}
    if args.json:
        print_json({"services": {r[0]: r[1] for r in rows}, "robots": robot_rows,
                    "event_log": log_status.model_dump() if log_status else None,
                    "llm_steer": llm_status.model_dump() if llm_status else None,
                    "up": supervised.model_dump() if supervised else None})
    else:
        def restarts(name: str) -> str:
            p = by_name.get(name)
            if p is None:
                return ""
            if p.state == "failed":
                return f"failed: exited {p.restarts + 1} times (last {p.last_exit}); left down"
            if not p.restarts and p.state == "running":
                return "running"
            return (f"{p.state}; restarted {p.restarts}x, last exit {p.last_exit}, up "
                    f"{p.seconds:.0f} s")
        columns = ["service", "state"] + (["under `steerposer up`"] if by_name else [])
        print_table(columns, [r + ([restarts(r[0])] if by_name else []) for r in rows],
                    title="steerposer status")
        if robot_rows:
            print_table(["robot", "sim", "planner", "doing"],
                        [[r, v["sim"], v["planner"], v["doing"]] for r, v in robot_rows.items()],
                        title="robots")
        else:
            print("robots: none on the bus")
        if log_status:
            print(f"event log: {log_status.events} events ({log_status.wal_events} in the "
                  f"WAL), {log_status.parquet_files} Parquet files, under "
                  f"{log_status.data_dir}")
        if llm_status:
            print(llm_status_line(llm_status))
    return 0


def llm_status_line(s: LlmStatus) -> str:
    """llm_steer's model, vectors and where its results came from, for people."""
    rows, proj = s.choice_rows, s.projections
    store = (f"the result store is {s.result_store}" if s.result_store
             else "no result store (STEERPOSER_LLM_RESULT_STORE=false)")
    return (f"llm_steer: {s.model_id} (vectors {', '.join(sorted(s.vectors)) or 'none'}), up "
            f"{s.up_seconds:.0f} s\n"
            f"  choose rows: {rows.computed:,} computed, {rows.memory:,} from memory, "
            f"{rows.store:,} from the result store; projections: {proj.computed:,} computed, "
            f"{proj.store:,} from the result store\n  {store}")


def _doing(state, planner_alive: bool) -> str:
    """One robot's activity for `status`: idle, or the episode running and what waits."""
    if not planner_alive:
        return "no planner: takes no tasks"
    if state is None:
        return "planner does not answer"
    waiting = f"; {state.queued} waiting" if state.queued else ""
    if state.episode_id is None:
        return f"idle (free){waiting}; {state.episodes_closed} episodes so far"
    return (f"running {state.episode_id} for {state.user_id}: {state.instruction!r} "
            f"({state.running_seconds:.0f} s){waiting}")


def _up_status(bus):
    """What `steerposer up` supervises (restarts), or None when no `up` runs."""

    try:
        return bus.request(KEY_UP_STATUS, UpStatusRequest(), UpStatusReply, timeout=2,
                           grace=0.3)
    except (BusError, TimeoutError):
        return None


def cmd_health(args: argparse.Namespace) -> int:
    """Exit 0 when the service's liveliness token is up (compose's healthcheck)."""
    bus = open_bus(durable=False)
    try:
        alive = bus.is_alive(args.service, timeout=args.timeout)
        # every robot's sim holds the token `sim`: one robot's health is its own claim
        if alive and args.robot is not None:
            alive = args.service in bus.robots(timeout=args.timeout).get(args.robot, set())
    finally:
        bus.close()
    what = f"robot {args.robot}'s {args.service}" if args.robot else args.service
    if not alive:
        raise CliError(f"{what} is not alive on the bus", 1)
    print(f"{what} is alive")
    return 0


# --------------------------------------------------------------------------------------
# query / replay
# --------------------------------------------------------------------------------------
def cmd_query(args: argparse.Namespace) -> int:


    try:
        request = QueryRequest(sql=args.sql, max_rows=args.max_rows)
    except ValidationError as e:  # e.g. a statement over the length limit
        raise CliError(f"bad query: {describe_validation_error(e)}", 2) from None
    with connect(durable=False) as bus:
        require_alive(bus, "event_log")
        reply = call(bus, QUERY_KEY, request, QueryReply)
    if args.json:
        print_json({"columns": reply.columns, "types": reply.types,
                    "rows": [dict(zip(reply.columns, r)) for r in reply.rows],
                    "truncated": reply.truncated})
    else:
        print_table(reply.columns, reply.rows)
        note = f" (truncated at {args.max_rows})" if reply.truncated else ""
        print(f"{len(reply.rows)} row(s){note} in {reply.seconds * 1000:.1f} ms")
    return 0


def _iso(value: str) -> datetime:
    try:
        d = datetime.fromisoformat(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an ISO date/time: {value!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=UTC)
    return d


def cmd_replay(args: argparse.Namespace) -> int:


    bad = [t for t in (args.type or []) if t not in EVENT_TYPES]
    if bad:
        raise CliError(f"unknown event type(s) {bad}; known: {sorted(EVENT_TYPES)}", 2)
    try:
        req = ReplayRequest(types=args.type, user_id=args.user, episode_id=args.episode,
                            since=args.since, until=args.until, limit=args.limit)
    except ValidationError as e:
        raise CliError(f"bad replay filter: {e.errors()[0]['msg']}", 2) from None
    events = []
    with connect(durable=False) as bus:
        require_alive(bus, "event_log")
        try:
            for chunk in bus.request_stream(REPLAY_KEY, req, ReplayChunk, timeout=60):
                events.extend(chunk.events)
        except (Unavailable, RequestFailed, TimeoutError) as e:
            raise CliError(str(e), 1) from None
    if args.json:
        print_json({"events": [json.loads(e) for e in events]})
        return 0
    rows = []
    for raw in events:
        ev = parse_event(raw)
        rows.append([ev.ts.strftime("%Y-%m-%d %H:%M:%S"), ev.type, ev.user() or "",
                     ev.episode() or "", ev.source, what(ev)])
    print_table(["ts", "type", "user", "episode", "source", "what"], rows)
    print(f"{len(rows)} event(s)")
    return 0


def _short(text: str | None, n: int = 48) -> str:
    text = " ".join((text or "").split())
    return text if len(text) <= n else text[:n - 1] + "…"


def _alphas(alpha: dict | None) -> str:
    return ", ".join(f"{c}={v:+.2f}" for c, v in (alpha or {}).items())


def what(ev) -> str:
    """One short line of an event's payload for `replay` (the rest: `replay --json`)."""
    t = ev.type
    if t == "task_requested":
        extra = [x for x in (_alphas(ev.alpha_override), ev.scene and f"scene {ev.scene}")
                 if x]
        return f'"{_short(ev.instruction, 40)}"' + (f" ({'; '.join(extra)})" if extra else "")
    if t == "lmp_code_generated":
        return f"{ev.lmp}: {_short(ev.code, 40)}" + (f" [error: {_short(ev.error, 30)}]"
                                                       if ev.error else "")
    if t == "trajectory_planned":
        return f"to {ev.target_object or '?'}, {len(ev.waypoints)} waypoints"
    if t == "outcome_recorded":
        done = "completed" if ev.completed else f"failed ({ev.failure or ev.reason or '?'})"
        placed = (f", let go of {ev.released_object} into {ev.placed_in or 'no receptacle'}"
                  if ev.released_object else "")
        return f"{done}; grasped {ev.grasped_object or 'nothing'}{placed}"
    if t == "episode_closed":
        verdict = "success" if ev.success else f"failure ({ev.failure_mode})"
        placed = f", placed in {ev.placed_in or '-'}" if ev.task_kind == "put_into" else ""
        return (f"chose {ev.chosen_object or '-'}, grasped {ev.grasped_object or '-'}{placed}: "
                f"{verdict}; alpha {_alphas(ev.alpha) or 'none'}")
    if t == "rating_submitted":
        score = (("like" if ev.score > 0 else "dislike") if ev.scale == "binary"
                 else f"{ev.score:g} stars")
        text = _short(ev.continuation or ev.query, 40)
        return f"{score}: {text}" if text else score
    if t == "alpha_updated":
        return f"{ev.concept}={ev.alpha:+.2f} ({ev.method}, {ev.n_ratings} ratings" + (
            "" if ev.relevant else ", not steering") + ")"
    if t in ("projections_computed", "decision_curve_computed", "reference_curve_computed"):
        return ev.concept
    if t == "steering_vector_trained":
        return f"{ev.concept} ({ev.method}, {ev.n_pairs} pairs)"
    if t == "error_raised":
        return f"{ev.code}: {_short(ev.message)}"
    return ""


# --------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's default, but say where help is
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n(see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="steerposer", description="Steer an LLM-driven robot towards what "
                 "each of its users prefers.")
    ap.add_argument("-v", "--verbose", action="store_true", help="log what happens")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("up", help="start every service as local processes, restart any "
                       "that exits (Ctrl-C stops)")
    p.add_argument("--only", nargs="+", metavar="SERVICE", help=f"of {SERVICES}")
    p.add_argument("--without", nargs="+", metavar="SERVICE")
    p.add_argument("--robots", type=between(1, 64, kind=int), default=1, metavar="N",
                   help="robots to run: a sim and a planner each, ids r1..rN (default 1: "
                   "STEERPOSER_ROBOT_ID, r1), beside one event_log, llm_steer, calibrator")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("status", help="which services are alive (and restarts under `up`), "
                       "the robots and what each is doing")
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=positive_seconds, default=1.0,
                   help="seconds to collect liveliness tokens (default 1)")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("health", help="exit 0 if SERVICE is alive on the bus (healthchecks)")
    p.add_argument("service", help=f"e.g. {', '.join(SERVICES)}")
    p.add_argument("--robot", type=robot_id, default=None,
                   help="for sim or planner: that robot's (default: any robot's)")
    p.add_argument("--timeout", type=positive_seconds, default=2.0)
    p.set_defaults(func=cmd_health)

    p = sub.add_parser("query", help="read-only SQL over the event log (view `events`)")
    p.add_argument("sql", type=non_empty)
    p.add_argument("--json", action="store_true")
    p.add_argument("--max-rows", type=between(1, 1_000_000, kind=int), default=1000)
    p.set_defaults(func=cmd_query)

    p = sub.add_parser("replay", help="events in log order, filtered")
    p.add_argument("--type", action="append", help="event type (repeatable)")
    p.add_argument("--user", type=name("user"))
    p.add_argument("--episode", type=name("episode id"))
    p.add_argument("--since", type=_iso, help="ISO time, UTC if no zone")
    p.add_argument("--until", type=_iso)
    p.add_argument("--limit", type=between(1, 10_000_000, kind=int))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_replay)

    for mod in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"steerposer.commands.{mod.name}")
        if hasattr(module, "register"):
            module.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        code = args.func(args)
    except CliError as e:
        # the whole verb ("vectors export", "sim grasp"), as argparse's own errors say it
        sub = [getattr(args, k, None) for k in ("vectors_command", "sim_verb",
                                                 "ratings_command", "action")]
        verb = " ".join([args.command, *[s for s in sub if isinstance(s, str)]])
        # one line: a multi-line message (DuckDB's) up to its first blank line, joined
        message = " ".join(str(e).strip().split("\n\n")[0].split())
        print(f"steerposer {verb}: {message}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
