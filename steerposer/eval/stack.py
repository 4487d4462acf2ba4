"""The running system an experiment needs: services alive, the concept vector trained,
the reference users' alpha learned.

:class:`ServiceStack` checks which services are alive and starts only the missing ones
with ``steerposer up --only ...`` (as ``steerposer demo`` does), waits for their
liveliness tokens, and on exit stops what it started, and only that.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console

from steerposer.cli_errors import CliError

REPO = Path(__file__).resolve().parents[2]
USERS_DIR = REPO / "datasets" / "users"
CONCEPTS_DIR = REPO / "datasets" / "concepts"

NEEDS = {
    "sweep": ["event_log", "llm_steer", "sim", "planner"],
    "users": ["event_log", "llm_steer", "sim", "calibrator", "planner"],
    "table2": ["event_log", "llm_steer", "calibrator"],
}

console = Console(stderr=True)     # stdout is reserved for --json


def say(message: str) -> None:
    console.print(f"eval: {message}", highlight=False)


class ServiceStack:
    """Context manager: the services in ``needed`` are alive inside it."""

    def __init__(self, needed: list[str], *, start: bool = True, steering_mode: str | None = None,
                 log_path: Path | None = None, startup_timeout: float = 1800.0):
        self.needed = list(dict.fromkeys(needed))
        self.start = start
        self.steering_mode = steering_mode
        self.log_path = log_path
        self.startup_timeout = startup_timeout
        self.started: list[str] = []
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "ServiceStack":
        from steerposer.cli import connect, service_exists, service_module

        not_built = [s for s in self.needed if not service_exists(s)]
        if not_built:
            raise CliError(f"not built yet: {', '.join(not_built)} (no "
                           f"{', '.join(service_module(s) for s in not_built)}.__main__)", 1)
        from steerposer.cli import _router_answers
        from steerposer.settings import CommonSettings

        router = CommonSettings().zenoh_router
        if _router_answers(router):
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
        say(f"starting {', '.join(missing)} (`steerposer up --only {' '.join(missing)}`; "
            f"output in {self.log_path or '/dev/null'})")
        self.proc = subprocess.Popen([sys.executable, "-m", "steerposer.cli", "up", "--only",
                                      *missing], env=env, stdout=out, stderr=subprocess.STDOUT,
                                     start_new_session=True, cwd=REPO)
        self.started = missing
        try:
            self._wait(missing)
        except BaseException:
            self.stop()
            raise
        return self

    def _wait(self, services: list[str]) -> None:
        from steerposer.cli import connect

        from steerposer.cli import _router_answers
        from steerposer.settings import CommonSettings

        deadline = time.monotonic() + self.startup_timeout
        router = CommonSettings().zenoh_router
        while not _router_answers(router):        # `up` starts one when none answers
            if self.proc is not None and self.proc.poll() is not None:
                raise CliError(f"`steerposer up` exited ({self.proc.returncode}) before the "
                               f"router came up; see {self.log_path}", 1)
            if time.monotonic() > deadline:
                raise CliError(f"no Zenoh router at {router} after {self.startup_timeout:.0f} s",
                               1)
            time.sleep(0.2)
        with connect(durable=False) as bus, console.status("waiting for services") as status:
            while True:
                alive = set(bus.alive_services())
                waiting = [s for s in services if s not in alive]
                if not waiting:
                    return
                if self.proc is not None and self.proc.poll() is not None:
                    raise CliError(f"`steerposer up` exited ({self.proc.returncode}) before "
                                   f"{', '.join(waiting)} came up; see {self.log_path}", 1)
                if time.monotonic() > deadline:
                    raise CliError(f"still not up after {self.startup_timeout:.0f} s: "
                                   f"{', '.join(waiting)} (see {self.log_path})", 1)
                status.update(f"waiting for {', '.join(waiting)} (a first start de-quantizes "
                              "the model and trains the concept vectors)")
                time.sleep(1.0)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        say(f"stopping {', '.join(self.started)}")
        os.killpg(self.proc.pid, signal.SIGINT)
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def __exit__(self, *exc) -> None:
        self.stop()


# ---------------------------------------------------------------------------------------
# What the experiments need inside the running system
# ---------------------------------------------------------------------------------------
def vectors(bus):
    """llm_steer's VectorsReply (model id, vectors with explained variance)."""
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest
    from steerposer.cli import call

    return call(bus, KEY_VECTORS, VectorsRequest(action="list"), VectorsReply, timeout=60)


def ensure_vector(bus, concept: str):
    """The concept's vector info; trains it from the built-in dataset when missing."""
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest
    from steerposer.cli import call

    reply = vectors(bus)
    for v in reply.vectors:
        if v.concept == concept:
            return reply, v
    dataset = CONCEPTS_DIR / f"{concept}.json"
    if not dataset.is_file():
        raise CliError(f"llm_steer has no {concept!r} vector and there is no {dataset} to "
                       "train it from", 1)
    say(f"llm_steer has no {concept!r} vector: training it from {dataset.relative_to(REPO)}")
    with console.status(f"training the {concept} vector"):
        reply = call(bus, KEY_VECTORS, VectorsRequest(action="train", concept=concept,
                                                      dataset_path=str(dataset)),
                     VectorsReply, timeout=1800)
    return reply, reply.trained


def calibrator_alpha(bus, user: str, concept: str):
    """The calibrator's current AlphaUpdated for (user, concept), or None."""
    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from steerposer.bus import RequestFailed, Unavailable

    try:
        reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user, concept=concept), AlphaReply,
                            timeout=60)
    except RequestFailed as e:
        if e.code == "unknown_user":          # no ratings yet: nothing learned
            return None
        raise CliError(f"calibrator: {e.code}: {e.message}", 1) from None
    except (Unavailable, TimeoutError) as e:
        raise CliError(f"calibrator: {e}", 1) from None
    return next((a for a in reply.alphas if a.concept == concept), None)


def ensure_user_alpha(bus, user: str, concept: str, vector_id: str, timeout: float = 900.0):
    """Import the reference user's rated history (idempotent: the import's event ids are
    content hashes) and wait until the calibrator's alpha covers all of it with the
    current vector. Returns the AlphaUpdated."""
    from steerposer.commands.calibrator import import_events, load_rated_pairs

    path = USERS_DIR / f"{user}.json"
    pairs = load_rated_pairs(path)
    want = 2 * len(pairs)
    current = calibrator_alpha(bus, user, concept)
    if current is not None and current.n_ratings >= want and current.vector_id == vector_id:
        return current
    say(f"importing {user}'s rated history ({path.relative_to(REPO)}, {want} ratings)")
    for event in import_events(user, pairs, source="eval"):
        bus.publish(event)
    if not bus.flush(timeout=30):
        raise CliError(f"{bus.pending} rating(s) of {user} not acknowledged by event_log", 1)
    deadline = time.monotonic() + timeout
    with console.status(f"the calibrator is learning {user}'s alpha"):
        while time.monotonic() < deadline:
            current = calibrator_alpha(bus, user, concept)
            if current is not None and current.n_ratings >= want and current.vector_id == vector_id:
                return current
            time.sleep(2.0)
    raise CliError(f"the calibrator did not learn {user}'s {concept} alpha from {want} ratings "
                   f"in {timeout:.0f} s (last: {json.dumps(current.model_dump(mode='json')) if current else None})",
                   1)
