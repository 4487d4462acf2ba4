"""`steerposer up`'s process supervision: start each service, restart it when it exits.

Like compose's ``restart: unless-stopped`` (what compose.yaml uses): a service that
exits while ``up`` runs is started again after a back-off that doubles from
``base_delay`` to ``max_delay`` and resets once it has stayed up ``stable_seconds``.
A service that exits ``max_quick_restarts`` times in a row within ``stable_seconds``
of starting is left down (state "failed") and the others keep running; so is one that
exits with code 2 (``CONFIG_EXIT``: a setting or argument it refused, which a restart
cannot mend). Every exit and
restart is printed; ``steerposer status`` shows restarts through the
``steerposer/up/status`` queryable.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from schemas.supervisor import SupervisedProcess, UpStatusReply
from spine.settings import CONFIG_EXIT


@dataclass
class Supervised:
    name: str
    argv: list[str]
    #: the process's environment (None: this one's)
    env: dict[str, str] | None = None
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    quick_exits: int = 0       # exits in a row within stable_seconds of a start
    last_exit: int | None = None
    restart_at: float | None = None
    failed_at: float | None = None
    log: list[str] = field(default_factory=list)

    @property
    def state(self) -> str:
        if self.failed_at is not None:
            return "failed"
        return "restarting" if self.restart_at is not None else "running"


class Supervisor:
    def __init__(self, *, base_delay: float = 1.0, max_delay: float = 30.0,
                 stable_seconds: float = 60.0, max_quick_restarts: int = 5,
                 out=None):
        self.base_delay = base_delay
        self.max_delay = max_delay
        self.stable_seconds = stable_seconds
        self.max_quick_restarts = max_quick_restarts
        self.out = out or sys.stderr
        self.items: list[Supervised] = []

    def say(self, message: str) -> None:
        print(f"up: {message}", file=self.out, flush=True)

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None
              ) -> Supervised:
        item = Supervised(name, argv, env)
        self.items.append(item)
        self._spawn(item)
        return item

    def _spawn(self, item: Supervised) -> subprocess.Popen:
        item.proc = proc = subprocess.Popen(item.argv, env=item.env)
        item.started_at = time.monotonic()
        item.restart_at = None
        return proc

    def poll(self) -> None:
        """Notice exits and start what is due. Call it every few tenths of a second."""
        now = time.monotonic()
        for item in self.items:
            if item.failed_at is not None:
                continue
            if item.restart_at is not None:
                if now >= item.restart_at:
                    item.restarts += 1
                    proc = self._spawn(item)
                    self.say(f"restarted {item.name} (pid {proc.pid}, restart "
                             f"{item.restarts})")
                continue
            code = item.proc.poll() if item.proc else None
            if code is None:
                continue
            item.last_exit = code
            ran = now - item.started_at
            if code == CONFIG_EXIT:
                item.failed_at = now
                self.say(f"{item.name} exited with {code}: it refused its settings or "
                         "arguments (the reason is in its output above); leaving it down, "
                         "since a restart would give the same answer (the other services "
                         "keep running)")
                continue
            item.quick_exits = item.quick_exits + 1 if ran < self.stable_seconds else 1
            if item.quick_exits > self.max_quick_restarts:
                item.failed_at = now
                self.say(f"{item.name} exited with {code} {item.quick_exits} times in a row "
                         f"within {self.stable_seconds:g} s of starting; leaving it down "
                         "(its output is above; the other services keep running)")
                continue
            delay = min(self.max_delay, self.base_delay * 2 ** (item.quick_exits - 1))
            item.restart_at = now + delay
            self.say(f"{item.name} exited with {code} after {ran:.0f} s; restarting it "
                     f"in {delay:g} s")

    def status(self) -> UpStatusReply:
        now = time.monotonic()
        return UpStatusReply(pid=os.getpid(), processes=[SupervisedProcess(
            name=i.name, state=i.state,
            pid=i.proc.pid if i.proc is not None and i.state == "running" else None,
            restarts=i.restarts, last_exit=i.last_exit,
            seconds=round(now - (i.failed_at or i.started_at), 1)) for i in self.items])

    def stop(self, order: list[str] | None = None, timeout: float = 15.0) -> None:
        """SIGTERM to every running process (those named in ``order`` first, in that
        order, the rest after), then wait; SIGKILL what is left after ``timeout``."""
        rank = {n: k for k, n in enumerate(order or [])}
        items = sorted(self.items, key=lambda i: rank.get(i.name, len(rank)))
        for item in items:
            if item.proc is not None and item.proc.poll() is None:
                item.proc.send_signal(signal.SIGTERM)
        for item in items:
            if item.proc is None:
                continue
            try:
                item.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                item.proc.kill()
                item.proc.wait(timeout=5)
