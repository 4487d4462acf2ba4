"""Request/reply of `steerposer up`'s supervisor (``steerposer/up/status``)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from schemas.events import StrictModel

KEY_UP_STATUS = "steerposer/up/status"


class UpStatusRequest(StrictModel):
    pass


class SupervisedProcess(StrictModel):
    name: str
    #: running; restarting (exited, started again after a back-off); failed (gave up:
    #: it kept exiting right after each start)
    state: Literal["running", "restarting", "failed"]
    pid: int | None = None
    restarts: int = Field(default=0, ge=0)
    #: the exit code of its last exit (negative: killed by that signal), if it exited
    last_exit: int | None = None
    #: seconds since it last started (or since it gave up)
    seconds: float = Field(default=0.0, ge=0)


class UpStatusReply(StrictModel):
    pid: int
    processes: list[SupervisedProcess]
