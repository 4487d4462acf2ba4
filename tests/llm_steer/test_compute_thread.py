"""Every torch computation of a process on one thread (services/llm_steer/compute_thread.py)."""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest

from services.llm_steer.compute_thread import computes, on_compute_thread


def test_work_from_any_thread_runs_on_the_one_compute_thread():
    def where() -> int:
        return threading.get_ident()

    here = on_compute_thread(where)
    with ThreadPoolExecutor(3) as pool:
        there = set(pool.map(lambda _: on_compute_thread(where), range(6)))
    assert there == {here}
    assert here != threading.get_ident()


def test_errors_reach_the_caller_and_nested_calls_run_in_place():
    def fails():
        raise KeyError("no such concept")

    with pytest.raises(KeyError, match="no such concept"):
        on_compute_thread(fails)

    # a computation that calls another one (train_builtin -> train) does not wait for itself
    def outer():
        return on_compute_thread(lambda: threading.get_ident()) == threading.get_ident()
    assert on_compute_thread(outer) is True

    class Thing:
        @computes
        def double(self, x: int) -> int:
            """Twice x."""
            return 2 * x
    assert Thing().double(21) == 42
    assert Thing.double.__doc__ == "Twice x."


def test_the_engine_computes_on_one_thread_whoever_asks(engine):
    """llm_steer's bus handlers call the engine from several threads (generate, choose
    workers): the model's blocks still run on one thread, so torch keeps one OpenMP team."""
    seen: set[int] = set()
    handle = engine.lm.layers[0].register_forward_pre_hook(
        lambda module, args: seen.add(threading.get_ident()))
    try:
        engine.choose("I would like a", [" apple", " cake"])
        with ThreadPoolExecutor(2) as pool:
            done = [pool.submit(engine.generate, ["Once upon a time"], max_new_tokens=3),
                    pool.submit(engine.choose, "I would like a", [" apple", " pear"])]
            for f in done:
                f.result()
    finally:
        handle.remove()
    assert len(seen) == 1
    assert seen != {threading.get_ident()}
