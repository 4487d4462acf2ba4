"""Run generated LMP code safely: allow-list check, then a separate, limited process.

Two walls, and the code must pass both:

1. :func:`services.planner.code_check.parse_checked` — the AST allow-list. Code that
   fails it never reaches an interpreter; the episode fails with the checker's reason.
2. :class:`Sandbox` — a child process (``sandbox_child.py``) that limits its own CPU
   seconds, address space, file writes, file descriptors and processes with
   ``resource.setrlimit``, leaves the network where the kernel lets it, drops root, and
   is killed by the parent when its wall-clock budget runs out.

The child sees the scene only as data the parent sent it (voxel positions and boxes of
the objects, the workspace); everything else — a nested LMP's code, executing a
trajectory — is a request the parent answers through :class:`SandboxHost`. Frames are
JSON + raw arrays (:mod:`wire`), never pickle. See docs/security.md for the threat model.

Usage::

    with Sandbox(policies, limits) as box:
        box.start(scene)
        result = box.run("planner", code, host)   # SandboxResult(ok, kind, error, ...)
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from services.planner.code_check import CheckPolicy, CodeRejected, parse_checked
from services.planner.wire import WireError, WireTimeout, read_frame, write_frame

CHILD_SCRIPT = Path(__file__).with_name("sandbox_child.py")


@dataclass(frozen=True)
class SandboxLimits:
    #: CPU seconds the child may use in all (startup imports included: about 0.5 s).
    cpu_seconds: int = 20
    #: Address-space limit. numpy + the interpreter need about 300 MB of it.
    memory_bytes: int = 1536 << 20
    #: Wall-clock seconds the child may spend computing, summed over the episode; time
    #: the parent spends answering its requests (model calls, the sim) does not count.
    wall_seconds: float = 20.0
    #: Seconds to start the interpreter and import numpy.
    startup_seconds: float = 30.0
    #: Nested LMP calls and execute calls per episode: a bound on what a loop of
    #: ``composer(...)`` calls can cost, beyond the checker's static loop bound.
    max_lmp_calls: int = 24
    max_executes: int = 6
    #: Drop to user nobody when started as root.
    drop_root: bool = True


class SandboxHost(Protocol):
    """What the parent does for the child. Both may raise to refuse the request."""

    def lmp_code(self, lmp: str, query: str) -> str:
        """Code for a nested LMP call (generated, and checked by the parent)."""

    def execute(self, movable: str, maps: dict[str, np.ndarray]) -> dict[str, Any]:
        """Plan and execute; return the scene after it (same form as ``start``'s)."""


@dataclass
class SandboxResult:
    ok: bool
    #: None when ok; else "rejected" (checker), "runtime" (the code raised), "api"
    #: (bad use of the API or a refused request), "timeout", "cpu", "memory", "crash".
    kind: str | None = None
    error: str | None = None
    child_seconds: float = 0.0
    lmp_calls: int = 0
    executes: int = 0


def _pipe_fds(proc: subprocess.Popen) -> tuple[int, int]:
    """The child's stdout and stdin descriptors (both pipes: it is started with PIPE)."""
    assert proc.stdout is not None and proc.stdin is not None
    return proc.stdout.fileno(), proc.stdin.fileno()


class SandboxError(RuntimeError):
    """The sandbox could not be started or was used wrongly (not the code's fault)."""


@dataclass
class _Budget:
    wall_left: float
    lmp_calls: int = 0
    executes: int = 0
    child_seconds: float = 0.0


class Sandbox:
    """One child process per episode; ``run`` may be called several times on it."""

    def __init__(self, policies: dict[str, CheckPolicy], limits: SandboxLimits | None = None):
        if not policies:
            raise SandboxError("a sandbox needs at least one LMP policy")
        self.policies = policies
        self.limits = limits or SandboxLimits()
        self.hardening: dict[str, Any] = {}
        self._proc: subprocess.Popen | None = None
        self._stderr: IO[bytes] | None = None
        self._scene: dict | None = None
        self._budget = _Budget(wall_left=self.limits.wall_seconds)
        self._dead: SandboxResult | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, scene: dict) -> None:
        """Spawn the child and give it the scene (``{"objects", "gripper", "workspace"}``)."""
        if self._proc is not None:
            raise SandboxError("sandbox already started")
        _validate_scene(scene)
        self._scene = scene
        limits = {"cpu_seconds": self.limits.cpu_seconds, "memory_bytes": self.limits.memory_bytes,
                  "drop_root": self.limits.drop_root}
        env = {"PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
               "MKL_NUM_THREADS": "1", "LANG": "C.UTF-8"}
        for name in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):  # see the env notes: needed here
            if name in os.environ:
                env[name] = os.environ[name]
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - the child's, closed by close()
        self._proc = subprocess.Popen(
            [sys.executable, "-I", str(CHILD_SCRIPT), json.dumps(limits)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
            env=env, cwd="/", close_fds=True, start_new_session=True)
        deadline = time.monotonic() + self.limits.startup_seconds
        try:
            fd_in, fd_out = _pipe_fds(self._proc)
            ready, _ = read_frame(fd_in, deadline)
            if ready.get("op") != "ready":
                raise SandboxError(f"sandbox child said {ready!r:.200} instead of ready")
            self.hardening = ready.get("hardening", {})
            policies = {name: p.to_dict() for name, p in self.policies.items()}
            write_frame(fd_out, {"op": "init", "policies": policies, "scene": scene})
            done, _ = read_frame(fd_in, deadline)
            if done.get("op") != "initialized":
                raise SandboxError(f"sandbox child said {done!r:.200} instead of initialized")
        except (WireError, SandboxError) as e:
            tail = self._stderr_tail()
            self.close()
            raise SandboxError(f"sandbox child failed to start: {e}. {tail}") from None

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            try:
                write_frame(_pipe_fds(proc)[1], {"op": "exit"})
                proc.wait(timeout=1.0)
            except (WireError, OSError, subprocess.TimeoutExpired):
                pass
        self._kill(proc)
        for stream in (proc.stdin, proc.stdout):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def __enter__(self) -> Sandbox:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # its own session: this kills only it
        with contextlib.suppress(subprocess.TimeoutExpired):  # SIGKILL does not fail
            proc.wait(timeout=5.0)

    def _stderr_tail(self, limit: int = 600) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0, os.SEEK_END)
            size = self._stderr.tell()
            self._stderr.seek(max(0, size - limit))
            text = self._stderr.read().decode("utf-8", "replace").strip()
        except (OSError, ValueError):
            return ""
        return f"child stderr: {text}" if text else ""

    # ------------------------------------------------------------------ running code
    def check(self, lmp: str, code: str) -> None:
        """Raise CodeRejected unless ``code`` passes ``lmp``'s policy for this scene."""
        if lmp not in self.policies:
            raise SandboxError(f"unknown LMP {lmp!r}; known: {sorted(self.policies)}")
        objects = self._scene["objects"] if self._scene else ()
        parse_checked(code, self.policies[lmp].with_scene(objects), filename=f"<lmp:{lmp}>")

    def run(self, lmp: str, code: str, host: SandboxHost) -> SandboxResult:
        """Check ``code``, run it in the child, answer its requests; never raises for bad code."""
        if self._dead is not None:
            return self._dead
        if self._proc is None:
            raise SandboxError("call start(scene) before run()")
        try:
            self.check(lmp, code)
        except CodeRejected as e:
            return self._result(False, "rejected", str(e))
        fd_in, fd_out = _pipe_fds(self._proc)
        write_frame(fd_out, {"op": "run", "lmp": lmp, "code": code})
        budget = self._budget
        while True:
            started = time.monotonic()
            try:
                header, arrays = read_frame(fd_in, started + max(0.0, budget.wall_left))
            except WireTimeout:
                budget.wall_left = 0.0
                return self._die("timeout", f"the code ran past its wall-clock limit of "
                                            f"{self.limits.wall_seconds:g} s")
            except WireError as e:
                return self._die_from_exit(str(e))
            spent = time.monotonic() - started
            budget.wall_left -= spent
            budget.child_seconds += spent
            op = header.get("op")
            if op == "done":
                if header.get("ok"):
                    return self._result(True)
                kind = header.get("kind") or "runtime"
                if kind == "memory":
                    return self._die("memory", str(header.get("error")))
                return self._result(False, kind, str(header.get("error"))[:2000])
            if op == "lmp":
                reply = self._answer_lmp(header, host)
            elif op == "execute":
                reply = self._answer_execute(header, arrays, host)
            else:
                return self._die("crash", f"the child sent an unknown request {op!r:.50}")
            try:
                reply_header, reply_arrays = reply
                write_frame(fd_out, reply_header, reply_arrays)
            except WireError as e:
                return self._die_from_exit(str(e))

    def _answer_lmp(self, header: dict, host: SandboxHost):
        budget = self._budget
        budget.lmp_calls += 1
        lmp, query = header.get("lmp"), header.get("query")
        if budget.lmp_calls > self.limits.max_lmp_calls:
            return {"ok": False, "error": f"more than {self.limits.max_lmp_calls} LMP calls"}, None
        if lmp not in self.policies or not isinstance(query, str):
            return {"ok": False, "error": f"unknown LMP {lmp!r:.50}"}, None
        try:
            code = host.lmp_code(lmp, query)
            self.check(lmp, code)
        except CodeRejected as e:
            return {"ok": False, "error": f"{lmp}({query!r}) code rejected: {e}"}, None
        except Exception as e:  # the host failed (model down...): the code's call fails
            return {"ok": False, "error": f"{lmp}({query!r}) failed: {e}"}, None
        return {"ok": True, "code": code}, None

    def _answer_execute(self, header: dict, arrays: dict, host: SandboxHost):
        budget = self._budget
        budget.executes += 1
        if budget.executes > self.limits.max_executes:
            return {"ok": False, "error": f"more than {self.limits.max_executes} execute calls"}, None
        movable = header.get("movable")
        if not isinstance(movable, str):
            return {"ok": False, "error": "execute without a movable"}, None
        try:
            scene = host.execute(movable, arrays)
            _validate_scene(scene)
        except Exception as e:
            return {"ok": False, "error": f"execute failed: {e}"}, None
        self._scene = scene
        return {"ok": True, "scene": scene}, None

    def _result(self, ok: bool, kind: str | None = None, error: str | None = None) -> SandboxResult:
        b = self._budget
        return SandboxResult(ok, kind, error, b.child_seconds, b.lmp_calls, b.executes)

    def _die(self, kind: str, error: str) -> SandboxResult:
        if self._proc is not None:
            self._kill(self._proc)
        self._dead = self._result(False, kind, error)
        return self._dead

    def _die_from_exit(self, wire_error: str) -> SandboxResult:
        proc = self._proc
        code = proc.wait(timeout=5.0) if proc is not None else None
        if code in (-signal.SIGXCPU, -signal.SIGKILL):
            return self._die("cpu", f"the code used up its CPU limit of {self.limits.cpu_seconds} s")
        return self._die("crash", f"the sandbox child died (exit {code}): {wire_error}. "
                                  f"{self._stderr_tail()}")


def _validate_scene(scene: dict) -> None:
    """The parent's own check of what it sends: fail here, not inside the child."""
    if not isinstance(scene, dict) or not {"objects", "gripper", "workspace"} <= scene.keys():
        raise SandboxError("scene needs objects, gripper and workspace")
    for name, record in scene["objects"].items():
        if not isinstance(name, str) or "position" not in record:
            raise SandboxError(f"scene object {name!r:.60} needs a position")
