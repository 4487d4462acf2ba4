"""Polling for a condition in tests that watch another process (the log, a producer)."""
from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(pred: Callable[[], object], timeout: float = 60.0, step: float = 0.1) -> bool:
    """True as soon as ``pred()`` is truthy, False after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return False
