"""Fixtures shared by every test: a real Zenoh router on a free loopback port, a data
directory per test, and helpers to run services as real processes."""
from __future__ import annotations

import fcntl
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
# The suite's two workers compete for the cores, as a fleet's processes do: the llm_steer
# processes it starts let torch's threads sleep between kernels (steerposer up --robots N
# does the same; tests/llm_steer/test_omp_settings.py tests the default's path).
os.environ.setdefault("STEERPOSER_LLM_OMP_SPIN_COUNT", "0")
# The planners the tests start do not warm llm_steer's prefix cache on their own: it would
# add model work beside every test that starts one, and make the model calls a test counts
# depend on when it began (tests/planner/test_warm_up.py turns it on).
os.environ.setdefault("STEERPOSER_PLANNER_WARM_UP", "false")
REPO = Path(__file__).resolve().parents[1]
SHARED_DATASETS = REPO.parent / "shared" / "datasets" / "steerposer"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Files with slow tests first (a stable sort: the rest keep their order). With the
    Makefile's ``--no-loadscope-reorder``, pytest-xdist hands files out in this order, so
    the few one-test files of a minute or two no longer start last, when the other
    worker has nothing left to run (xdist's own order puts files with many tests first)."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "data"
    d.mkdir()
    monkeypatch.setenv("STEERPOSER_DATA_DIR", str(d))
    return d


@pytest.fixture
def zenoh_router(monkeypatch: pytest.MonkeyPatch, data_dir: Path) -> Iterator[str]:
    """A Zenoh router (in this process) on a free 127.0.0.1 port; env points at it."""
    from spine.bus import open_router
    from spine.settings import CommonSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER", endpoint)
    session = open_router(CommonSettings(zenoh_router=endpoint))
    yield endpoint
    session.close()


@pytest.fixture
def bus(zenoh_router: str):
    from spine.bus import Bus

    b = Bus.open("test")
    yield b
    b.close()


class ServiceProcess:
    """A service run as ``python -m <module>`` with this test's environment."""

    def __init__(self, module: str, env: dict[str, str] | None = None,
                 log_path: Path | None = None):
        self.module = module
        self.env = {**os.environ, **(env or {})}
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None

    def start(self) -> ServiceProcess:
        # the process's log, open while it runs
        out = open(self.log_path, "ab") if self.log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen([sys.executable, "-m", self.module], env=self.env,
                                     stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        return self

    def kill9(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 15.0) -> int | None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode if self.proc else None

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path else ""


@pytest.fixture
def service(tmp_path: Path, zenoh_router: str):
    """Factory: ``service("event_log", wait_alive=bus)`` starts a service process."""
    started: list[ServiceProcess] = []

    def start(module: str, *, env: dict[str, str] | None = None, alive: str | None = None,
              bus=None, timeout: float = 60.0) -> ServiceProcess:
        sp = ServiceProcess(module, env, tmp_path / f"{module.replace('.', '_')}.log").start()
        started.append(sp)
        if alive and bus is not None:
            deadline = time.monotonic() + timeout
            while not bus.is_alive(alive, timeout=0.5):
                if not sp.alive:
                    raise RuntimeError(f"{module} exited:\n{sp.output()[-3000:]}")
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{module} not alive after {timeout}s:\n"
                                       f"{sp.output()[-3000:]}")
                time.sleep(0.1)
        return sp

    yield start
    for sp in started:
        sp.stop()


# --------------------------------------------------------------------------------------
# The real default model, loaded once per session (shared by calibrator/planner tests).
# The de-quantized model is cached in <repo>/data/models (git-ignored), so a fresh clone
# pays the de-quantization once per machine.
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def model_cache_dir() -> Path:
    return Path(os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or REPO / "data" / "models")


@pytest.fixture(scope="session")
def steer_engine(tmp_path_factory, model_cache_dir):
    """A SteerEngine on the default model with the built-in healthiness vector trained
    into a session data dir (``steer_engine.vectors_dir``)."""
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings

    data = tmp_path_factory.mktemp("engine_data")
    # (no result store: what a test computes does not depend on what ran before it)
    settings = LlmSteerSettings(model_cache_dir=str(model_cache_dir), result_store=False)
    # pytest-xdist workers share the parent of their basetemp: the first one to get here
    # trains the vector and the others copy it (training is ~20 s of CPU per worker)
    shared = tmp_path_factory.getbasetemp().parent / "session_vectors"
    with (shared.parent / "session_vectors.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (shared / "done").exists():
            shutil.copytree(shared / "vectors", data / "vectors")
        eng = SteerEngine(settings=settings, common=CommonSettings(data_dir=data))
        if "healthiness" in eng.missing_builtin_concepts():
            eng.train_builtin(["healthiness"], progress=False)
            shutil.rmtree(shared, ignore_errors=True)
            shutil.copytree(eng.vectors_dir, shared / "vectors")
            (shared / "done").touch()
    return eng
