"""The fleet's batching: concurrent ``choose`` requests in one forward pass, fairly.

Every robot's planner asks llm_steer for its decision (a ``choose_batch`` of a few rows),
and the calibrator asks for decision curves. On CPU one forward pass of the default model
costs about the same for 1 row as for 16 (it is bound by reading the weights), so requests
that wait while the model is busy are merged: :class:`ChooseBatcher` runs one
``SteerEngine.choose_batch`` over their rows (each row keeps its own prompt, options and
steering; a row's result does not depend on its batch) and hands each request its rows'
results.

Fairness (:func:`take_fair`): pending requests queue per requester ("planner-r2",
"calibrator", ...), in arrival order. A batch is led by the oldest request of the
requester whose turn it is (round-robin), then filled round by round with at most one
request per requester per round, while the rows fit (``max_rows``) and the request can
share the batch (same frame and number of options). So a requester that sends many
requests (a curve scan, an eval) takes one turn in each round like everybody else, and
every requester with something pending leads a batch within as many batches as there
are requesters: no robot starves.

A batch that fails is retried request by request, so one request's bad input (a prompt
too long, an unknown concept) fails only that request.
"""
from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from services.llm_steer.errors import LlmError

log = logging.getLogger("steerposer.llm_steer.batcher")

#: (prompt, options, steering) as SteerEngine.choose_batch takes them
Row = tuple[str, Sequence[str], Any]


@dataclass
class Pending:
    """One request waiting for its turn."""

    requester: str
    rows: list[Row]
    #: what rows must share to be in one batch: chat, system, history, prefix cache use,
    #: number of options (the prefix may differ: it is folded into the rows)
    frame: tuple
    prefix: str | None
    history: list = field(default_factory=list)
    future: Future = field(default_factory=Future)
    queued_at: float = field(default_factory=time.monotonic)

    @property
    def n_rows(self) -> int:
        return len(self.rows)


def take_fair(queues: OrderedDict[str, deque[Pending]], turn: int, max_rows: int
              ) -> tuple[list[Pending], int]:
    """The next batch, taken out of ``queues`` (requester -> its pending requests, oldest
    first), and the next turn. ``turn`` counts batches: the requester at ``turn`` modulo
    the requesters with something pending leads. Pure: the fairness rule, unit-tested."""
    order = [r for r, q in queues.items() if q]
    if not order:
        return [], turn
    start = turn % len(order)
    rotation = order[start:] + order[:start]
    leader = queues[rotation[0]].popleft()
    batch, rows = [leader], leader.n_rows
    round_no = 0
    while True:          # rounds: at most one request per requester per round
        first, took = round_no == 0, False
        for requester in rotation:
            q = queues[requester]
            if not q or (first and requester == leader.requester):
                continue  # (the leader was its requester's request of the first round)
            head = q[0]  # a requester's requests keep their order: only its oldest may go
            if head.frame != leader.frame or rows + head.n_rows > max_rows:
                continue
            batch.append(q.popleft())
            rows += head.n_rows
            took = True
        round_no += 1
        if not took and not first:
            break
    for requester in [r for r, q in queues.items() if not q]:
        del queues[requester]
    return batch, turn + 1


class ChooseBatcher:
    """Merge concurrent choose requests into engine calls (see the module's doc).

    ``run(rows, frame_kwargs)`` is ``SteerEngine.choose_batch`` (rows, then chat, system,
    history, prefix / row_prefixes, use_prefix_cache as keywords). :meth:`submit` blocks
    until the request's results are there; one thread forms and runs the batches.
    """

    def __init__(self, run: Callable[..., list], *, max_rows: int = 64,
                 wait_seconds: float = 0.0):
        self.run = run
        self.max_rows = max_rows
        self.wait_seconds = wait_seconds
        self._queues: OrderedDict[str, deque[Pending]] = OrderedDict()
        self._cond = threading.Condition()
        self._turn = 0
        self._closed = False
        #: batches run, requests answered, and the largest batch (requests): bench/tests
        self.batches = 0
        self.requests = 0
        self.largest = 0
        self._thread = threading.Thread(target=self._loop, name="choose-batcher", daemon=True)
        self._thread.start()

    def submit(self, requester: str | None, rows: list[Row], *, chat: bool = False,
               system: str | None = None, history: Sequence = (), prefix: str | None = None,
               use_prefix_cache: bool = True, timeout: float | None = None) -> list:
        if not rows:
            raise LlmError("bad_request", "choose needs at least one row")
        k = len(list(rows[0][1]))
        history_key = tuple((m.role, m.content) if hasattr(m, "role") else tuple(m)
                            for m in history)
        frame = (chat, system, history_key, use_prefix_cache, k,
                 # a chat frame's prefix is its system line and history: never folded
                 prefix if chat else None)
        item = Pending(requester or "anonymous", list(rows), frame, prefix, list(history))
        with self._cond:
            if self._closed:
                raise LlmError("stopping", "llm_steer is stopping")
            self._queues.setdefault(item.requester, deque()).append(item)
            self._cond.notify_all()
        return item.future.result(timeout=timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
            left = [p for q in self._queues.values() for p in q]
            self._queues.clear()
        for p in left:
            p.future.set_exception(LlmError("stopping", "llm_steer is stopping"))

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._closed or any(self._queues.values()))
                if self._closed:
                    return
            if self.wait_seconds:   # let requests sent at the same moment join
                time.sleep(self.wait_seconds)
            with self._cond:
                batch, self._turn = take_fair(self._queues, self._turn, self.max_rows)
            if batch:
                self._run(batch)

    def _run(self, batch: list[Pending]) -> None:
        self.batches += 1
        self.requests += len(batch)
        self.largest = max(self.largest, len(batch))
        try:
            results = self._call(batch)
        except LlmError as e:
            if e.code == "stopping" or len(batch) == 1:
                for p in batch:
                    p.future.set_exception(e)
                return
            # one request's bad input must not fail the others: each on its own
            for p in batch:
                try:
                    p.future.set_result(self._call([p]))
                except Exception as single:
                    p.future.set_exception(single)
            return
        except Exception as e:  # a bug: every waiting request gets the error, none hangs
            for p in batch:
                p.future.set_exception(e)
            return
        at = 0
        for p in batch:
            p.future.set_result(results[at:at + p.n_rows])
            at += p.n_rows

    def _call(self, batch: list[Pending]) -> list:
        lead = batch[0]
        chat, system, use_prefix_cache = lead.frame[0], lead.frame[1], lead.frame[3]
        rows = [row for p in batch for row in p.rows]
        kwargs: dict[str, Any] = {"chat": chat, "system": system, "history": lead.history,
                                  "use_prefix_cache": use_prefix_cache}
        prefixes = {p.prefix for p in batch}
        if chat or len(prefixes) == 1:
            kwargs["prefix"] = lead.prefix   # one shared prefix: its KV is cached and reused
        else:
            kwargs["row_prefixes"] = [p.prefix for p in batch for _ in p.rows]
        return self.run(rows, **kwargs)
