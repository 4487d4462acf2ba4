"""One thread for all of a process's torch computation.

torch's CPU kernels run in libgomp (OpenMP) thread teams, one team per thread that calls
them. Once a process holds more OpenMP threads than CPUs, libgomp stops spinning between
parallel regions (its "throttled" wait: 100 spins instead of ~300,000), so each of the
~750 small kernels of a forward pass pays a sleep and a wake-up. Measured on 2 cores: an
80-token ``generate`` took 0.22 s from the one thread that had always computed, and
0.39 s from the same thread once a second thread had called torch a single time.

llm_steer's bus handlers run on several threads (generate, the choose workers, vectors).
So the engine sends every torch call through :func:`on_compute_thread`, which runs it on
one long-lived thread and waits for it: one OpenMP team per process, whichever thread
asks.
"""
from __future__ import annotations

import functools
import os
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")

_lock = threading.Lock()
_jobs: queue.SimpleQueue | None = None
_thread: threading.Thread | None = None


def _serve(jobs: queue.SimpleQueue) -> None:
    while True:
        future, fn, args, kwargs = jobs.get()
        if not future.set_running_or_notify_cancel():
            continue
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:   # noqa: BLE001 - handed to the caller, which re-raises
            future.set_exception(e)


def on_compute_thread(fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> R:
    """``fn(*args, **kwargs)`` on the compute thread (at once when called from it), its
    result or its exception."""
    global _jobs, _thread
    if threading.current_thread() is _thread:
        return fn(*args, **kwargs)
    with _lock:
        if _thread is None or _jobs is None:
            _jobs = queue.SimpleQueue()
            # A daemon: an idle compute thread must not keep the interpreter alive.
            _thread = threading.Thread(target=_serve, args=(_jobs,), name="torch-compute",
                                       daemon=True)
            _thread.start()
        jobs = _jobs
    future: Future = Future()
    jobs.put((future, fn, args, kwargs))
    return future.result()


def on_it() -> bool:
    """Whether the calling thread is the compute thread (a computation that waits for
    another one from there would wait forever)."""
    return threading.current_thread() is _thread


def computes(method: Callable[P, R]) -> Callable[P, R]:
    """A method whose body runs on the compute thread (see :func:`on_compute_thread`)."""
    @functools.wraps(method)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        return on_compute_thread(method, *args, **kwargs)
    return wrapper


def _forget_after_fork() -> None:
    # a forked child has no such thread: it starts its own when it first computes
    global _jobs, _thread
    _jobs, _thread = None, None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_after_fork)
