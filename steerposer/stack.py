"""Bring up the services a command needs, and take down only what it brought up.

:class:`ServiceStack` asks the bus which services are alive (their liveliness tokens),
starts only the missing ones with ``steerposer up --only ...`` in its own process group,
waits until every one is alive, and on exit stops what it started (unless ``keep``).
``steerposer demo`` and ``steerposer eval`` both stand on it.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from rich.console import Console

from spine.router import router_answers
from steerposer.cli_common import connect, service_exists, service_module
from steerposer.cli_errors import CliError

REPO = Path(__file__).resolve().parents[1]


def ready_robots(bus, timeout: float = 2.0) -> list[str]:
    """The robots whose sim and planner both run, by id."""
    return [r for r, roles in bus.robots(timeout=timeout).items() if {"sim", "planner"} <= roles]


class ServiceStack:
    """Context manager: the services in ``needed`` are alive inside it."""

    def __init__(self, needed: list[str], *, start: bool = True, steering_mode: str | None = None,
                 log_path: Path | None = None, startup_timeout: float = 1800.0,
                 keep: bool = False, label: str = "steerposer",
                 console: Console | None = None, robots: int = 1):
        self.needed = list(dict.fromkeys(needed))
        self.start = start
        self.steering_mode = steering_mode
        self.log_path = log_path
        self.startup_timeout = startup_timeout
        self.keep = keep
        self.label = label
        self.console = console or Console(stderr=True)
        #: robots (a sim and a planner each) to start when the sim or planner is missing
        self.robots = robots
        self.started: list[str] = []
        self.proc: subprocess.Popen | None = None
        self._sigterm_before: Any = None

    def say(self, message: str) -> None:
        self.console.print(f"{self.label}: {message}", highlight=False)

    def __enter__(self) -> ServiceStack:
        from spine.settings import CommonSettings

        not_built = [s for s in self.needed if not service_exists(s)]
        if not_built:
            raise CliError(f"not built yet: {', '.join(not_built)} (no "
                           f"{', '.join(service_module(s) for s in not_built)}.__main__)", 1)
        router = CommonSettings().zenoh_router
        if router_answers(router):
            with connect(durable=False) as bus:
                alive = set(bus.alive_services())
        else:   # no router: nothing runs yet (`steerposer up` starts the router too)
            if not self.start:
                raise CliError(f"no Zenoh router answers at {router}, so no service runs "
                               "(start them with `steerposer up`, or drop --no-start)", 1)
            alive = set()
        missing = [s for s in self.needed if s not in alive]
        if self.steering_mode and "planner" in self.needed and "planner" in alive:
            raise CliError("the planner is already running, with its own steering mode: stop "
                           "it or leave out --steering-mode", 1)
        if not missing:
            return self
        if not self.start:
            raise CliError(f"not running: {', '.join(missing)} (start them with `steerposer up`, "
                           "or drop --no-start)", 1)
        env = dict(os.environ)
        if self.steering_mode:
            env["STEERPOSER_PLANNER_STEERING_MODE"] = self.steering_mode
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL
        fleet = ["--robots", str(self.robots)] if self._fleet_started(missing) else []
        self.say(f"starting {', '.join(missing)} (`steerposer up {' '.join(fleet + ['--only'])} "
                 f"{' '.join(missing)}`; output in {self.log_path or '/dev/null'})")
        self.proc = subprocess.Popen([sys.executable, "-m", "steerposer.cli", "up", *fleet,
                                      "--only", *missing], env=env, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True, cwd=REPO)
        self.started = missing
        self._take_sigterm()
        try:
            self._wait(missing)
        except BaseException:
            try:
                self.stop(force=True)
            finally:
                self._give_back_sigterm()
            raise
        return self

    def _wait(self, services: list[str]) -> None:
        from spine.settings import CommonSettings

        deadline = time.monotonic() + self.startup_timeout
        router = CommonSettings().zenoh_router
        while not router_answers(router):        # `up` starts one when none answers
            self._check_up("the router came up")
            if time.monotonic() > deadline:
                raise CliError(f"no Zenoh router at {router} after {self.startup_timeout:.0f} s",
                               1)
            time.sleep(0.2)
        with connect(durable=False) as bus, self.console.status("waiting for services") as status:
            while True:
                alive = set(bus.alive_services())
                waiting = [s for s in services if s not in alive]
                if not waiting and self._fleet_started(services):
                    # every robot started, not only the first to come up
                    ready = ready_robots(bus)
                    if len(ready) < self.robots:
                        waiting = [f"robots ({len(ready)} of {self.robots} ready)"]
                if not waiting:
                    return
                self._check_up(f"{', '.join(waiting)} came up")
                if time.monotonic() > deadline:
                    raise CliError(f"still not up after {self.startup_timeout:.0f} s: "
                                   f"{', '.join(waiting)} (see {self.log_path})", 1)
                status.update(f"waiting for {', '.join(waiting)} (a first start de-quantizes "
                              "the model and trains the concept vectors)")
                time.sleep(1.0)

    def _fleet_started(self, services: list[str]) -> bool:
        return self.robots > 1 and {"sim", "planner"} <= set(services)

    def _check_up(self, before: str) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise CliError(f"`steerposer up` exited ({self.proc.returncode}) before {before}; "
                           f"see {self.log_path}", 1)

    def stop(self, force: bool = False) -> None:
        """Stop what this stack started (SIGINT to its process group, then SIGKILL).
        With ``keep`` it stays up, unless ``force`` (start-up failed)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        if self.keep and not force:
            self.say(f"leaving {', '.join(self.started)} running (pid {self.proc.pid})")
            return
        self.say(f"stopping {', '.join(self.started)}")
        os.killpg(self.proc.pid, signal.SIGINT)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def _take_sigterm(self) -> None:
        """A SIGTERM (``kill``, ``timeout``) goes the way of a Ctrl-C while this stack
        runs what it started: the command keeps what it has and stops the services, rather
        than dying and leaving them running in their own session."""
        if threading.current_thread() is not threading.main_thread():
            return

        def as_ctrl_c(signum, frame):
            raise KeyboardInterrupt

        self._sigterm_before = signal.signal(signal.SIGTERM, as_ctrl_c)

    def _give_back_sigterm(self) -> None:
        before, self._sigterm_before = self._sigterm_before, None
        if before is not None:
            signal.signal(signal.SIGTERM, before)

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self._give_back_sigterm()
