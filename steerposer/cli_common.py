"""What every verb of the ``steerposer`` command line shares: the services it knows, a bus
for one call (with CLI-shaped errors: a :class:`CliError` and exit 1 instead of a
traceback), and output as a table or one JSON object.

Verbs import these at the top of their module (``steerposer/commands/*``, ``stack``,
``eval``); ``cli.py`` only builds the parser and runs a verb.
"""
from __future__ import annotations

import importlib.util
import json
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from pydantic import ValidationError

from spine.bus import Bus
from spine.errors import RequestFailed, Unavailable
from spine.settings import CommonSettings, describe_settings_error
from steerposer.cli_errors import CliError

#: What `steerposer up` starts, in order (the event log first: others publish to it).
SERVICES = ["event_log", "llm_steer", "sim", "calibrator", "planner"]
#: One of each per robot (`steerposer up --robots N`).
ROBOT_SERVICES = ("sim", "planner")


def service_module(name: str) -> str:
    return "event_log" if name == "event_log" else f"services.{name}"


def service_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(f"{service_module(name)}.__main__") is not None
    except ModuleNotFoundError:
        return False


def common_settings() -> CommonSettings:
    """The STEERPOSER_* settings, or CliError (exit 2) naming the one that does not parse."""
    try:
        return CommonSettings()
    except ValidationError as e:
        raise CliError(describe_settings_error(CommonSettings, e), 2) from None


def open_bus(service: str = "cli", durable: bool = True) -> Bus:
    """A bus for a CLI call, or CliError (exit 1) within the connect timeout."""
    settings = common_settings()
    try:  # a CLI call must not wait for ever for a router that is down or refuses it
        return Bus.open(service, settings, durable=durable,
                        connect_timeout=settings.cli_connect_timeout)
    except (Unavailable, ValueError) as e:  # ValueError: an unreadable password file
        raise CliError(str(e), 1) from None


@contextmanager
def connect(service: str = "cli", durable: bool = True) -> Iterator[Bus]:
    """A bus for one CLI call; flushes published events before returning."""
    bus = open_bus(service, durable)
    try:
        yield bus
    finally:
        if durable and bus.pending and not bus.flush(
                timeout=float(os.environ.get("STEERPOSER_CLI_FLUSH", "10"))):
            bus.close()
            raise CliError(f"{bus.pending} event(s) not acknowledged by event_log "
                           "(is it running? `steerposer status`)", 1)
        bus.close()


def require_alive(bus, service: str, timeout: float = 2.0) -> None:
    if not bus.wait_alive(service, timeout=timeout):
        raise CliError(f"{service} is not running (start everything with `steerposer up`, "
                       f"or `python -m {service_module(service)}`)", 1)


def robot_id(text: str) -> str:
    """argparse type of ``--robot``: a robot id (lowercase letters, digits, '-', 1..32)."""
    import argparse
    import re

    from schemas.events import ROBOT_ID_PATTERN

    if not re.match(ROBOT_ID_PATTERN, text):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a robot id (lowercase letters, digits and '-', 1 to 32)")
    return text


def require_robot(bus, robot: str, role: str = "sim") -> None:
    """CliError (exit 1) unless robot ``robot``'s ``role`` (sim, planner) is on the bus,
    naming the robots that are."""
    robots = bus.robots(timeout=1.0)
    if role in robots.get(robot, set()):
        return
    known = ", ".join(f"{r} ({'+'.join(sorted(roles))})" for r, roles in robots.items())
    what = (f"no robot {robot!r} on the bus: its {role} is not running" if robot not in robots
            else f"robot {robot!r} has no {role} running")
    raise CliError(what + (f"; robots: {known}" if known
                           else "; no robot runs (start them: `steerposer up`)"), 1)


def robot_states(bus, robots: list[str], timeout: float = 3.0) -> dict:
    """robot id -> its planner's PlannerState (None when its planner does not answer)."""
    from schemas.planner import PlannerState, PlannerStateRequest, planner_state_key

    out: dict = {}
    for robot in robots:
        try:
            out[robot] = bus.request(planner_state_key(robot), PlannerStateRequest(),
                                     PlannerState, timeout=timeout, grace=0.3)
        except (Unavailable, RequestFailed, TimeoutError):
            out[robot] = None
    return out


def call(bus, key: str, request, reply_model, timeout: float | None = None):
    """bus.request with CLI-shaped errors."""
    try:
        return bus.request(key, request, reply_model, timeout=timeout)
    except Unavailable as e:
        raise CliError(str(e), 1) from None
    except RequestFailed as e:
        raise CliError(f"{e.code}: {e.message}", 1) from None
    except TimeoutError as e:
        raise CliError(f"timed out: {e}", 1) from None


def print_json(obj) -> None:
    print(json.dumps(obj, default=str))


def print_table(columns: list[str], rows: list[list], title: str | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    for c in columns:
        table.add_column(str(c))
    for r in rows:
        table.add_row(*["" if v is None else str(v) for v in r])
    Console(width=max(100, min(250, os.get_terminal_size().columns
                                  if sys.stdout.isatty() else 200))).print(table)
