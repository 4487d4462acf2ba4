"""llm_steer serves the fleet (issue 17): concurrent choose requests share one forward
pass, fairly.

- fast: the fairness rule (:func:`take_fair`) and the batcher around a stand-in engine
  call: round-robin per requester, a flooding requester does not starve a robot, and one
  request's bad input fails only that request;
- real model: requests sent at once by three "robots" (different prompts, prefixes,
  alphas and concepts) get the answers they get one by one, from one batch, counted in
  forward passes.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque

import pytest

from schemas.llm import Steering
from services.llm_steer.batcher import ChooseBatcher, Pending, take_fair
from services.llm_steer.errors import LlmError


def _pending(requester: str, rows: int = 2, frame: tuple = ("f",), prefix: str = "p") -> Pending:
    return Pending(requester, [(f"{requester}-{i}", ["a", "b"], None) for i in range(rows)],
                   frame, prefix)


def _queues(*items: Pending) -> OrderedDict:
    q: OrderedDict = OrderedDict()
    for p in items:
        q.setdefault(p.requester, deque()).append(p)
    return q


def test_a_batch_takes_one_request_per_requester_per_round_and_the_lead_rotates():
    flood = [_pending("calibrator") for _ in range(5)]
    queues = _queues(*flood, _pending("planner-r1"), _pending("planner-r2"))
    batch, turn = take_fair(queues, 0, max_rows=6)
    # 6 rows: one request of each requester, not the calibrator's first three
    assert [p.requester for p in batch] == ["calibrator", "planner-r1", "planner-r2"]
    assert turn == 1 and len(queues["calibrator"]) == 4 and "planner-r1" not in queues

    queues = _queues(*[_pending("calibrator") for _ in range(3)], _pending("planner-r1"),
                     _pending("planner-r2"))
    # the turn picks the leader among those waiting; the others follow in rotation
    batch, _ = take_fair(queues, 1, max_rows=4)
    assert [p.requester for p in batch] == ["planner-r1", "planner-r2"]
    # rows allowing, later rounds take more from those who still wait
    queues = _queues(*[_pending("calibrator") for _ in range(3)], _pending("planner-r1"))
    batch, _ = take_fair(queues, 0, max_rows=100)
    assert [p.requester for p in batch] == ["calibrator", "planner-r1", "calibrator",
                                            "calibrator"]


def test_only_requests_that_can_share_a_frame_join_and_a_requester_keeps_its_order():
    chat = _pending("planner-r2", frame=("chat",))
    later = _pending("planner-r2")
    queues = _queues(_pending("planner-r1"), chat, later, _pending("planner-r3"))
    batch, turn = take_fair(queues, 0, max_rows=64)
    # r2's oldest request needs another frame: r2 waits (its later one may not overtake)
    assert [p.requester for p in batch] == ["planner-r1", "planner-r3"]
    batch, _ = take_fair(queues, turn, max_rows=64)
    assert batch == [chat]
    assert take_fair(queues, 5, max_rows=64)[0] == [later]
    assert take_fair(queues, 6, max_rows=64) == ([], 6)


def test_no_requester_starves_a_flood_of_requests_from_another():
    """Every requester with something pending leads a batch within as many batches as
    there are requesters, however many requests another one keeps sending."""
    queues = _queues(*[_pending("calibrator", rows=64) for _ in range(50)])
    for r in ("planner-r1", "planner-r2", "planner-r3"):
        queues[r] = deque([_pending(r, rows=64)])
    served_at = {}
    turn = 0
    for n in range(10):
        batch, turn = take_fair(queues, turn, max_rows=64)
        for p in batch:
            served_at.setdefault(p.requester, n)
        queues["calibrator"].append(_pending("calibrator", rows=64))  # it keeps flooding
    assert set(served_at) == {"calibrator", "planner-r1", "planner-r2", "planner-r3"}
    assert max(served_at.values()) <= 3, served_at


def test_the_batcher_merges_what_waits_and_a_bad_request_fails_alone():
    gate = threading.Event()
    calls: list[list] = []

    def run(rows, **kw):
        gate.wait(5)
        calls.append([r[0] for r in rows])
        if any(r[0] == "bad" for r in rows):
            raise LlmError("prompt_too_long", "too long")
        return [f"answer {r[0]}" for r in rows]

    batcher = ChooseBatcher(run, max_rows=64)
    out: dict = {}

    def ask(who, prompt):
        try:
            out[who] = batcher.submit(who, [(prompt, ["a", "b"], None)], prefix="p")
        except LlmError as e:
            out[who] = e.code

    first = threading.Thread(target=ask, args=("planner-r1", "one"))
    first.start()
    time.sleep(0.2)          # the first batch is running (held at the gate)
    rest = [threading.Thread(target=ask, args=(who, prompt))
            for who, prompt in [("planner-r2", "two"), ("planner-r3", "bad"),
                                ("planner-r4", "four")]]
    for t in rest:
        t.start()
    time.sleep(0.2)
    gate.set()
    for t in [first, *rest]:
        t.join(10)
    batcher.close()
    assert out == {"planner-r1": ["answer one"], "planner-r2": ["answer two"],
                   "planner-r3": "prompt_too_long", "planner-r4": ["answer four"]}
    # one batch alone, then the three that waited in one call, then each retried alone
    assert calls[0] == ["one"] and sorted(calls[1]) == ["bad", "four", "two"]
    assert sorted(map(tuple, calls[2:])) == [("bad",), ("four",), ("two",)]


# --------------------------------------------------------------------------------------
# the real model
# --------------------------------------------------------------------------------------
DECISION = "The robot picked up one of the objects on the table ({objects}) and brought the user the"


def _request(user: str):
    objects = ["apple", "chocolate", "granola", "pasta"]
    return [(DECISION.format(objects=", ".join(objects[i:] + objects[:i])),
             [" " + o for o in objects[i:] + objects[:i]]) for i in (0, 2)]


def test_concurrent_requests_get_their_sequential_answers_from_one_forward_pass(engine,
                                                                              monkeypatch):
    # the passes are counted: no row may come from the engine's choice cache
    monkeypatch.setattr(engine.choice_cache, "capacity", 0)
    # three robots: their own request (prefix), alpha and concept
    asks = {"planner-r1": ("User: grab me a snack\n", Steering(alpha={"healthiness": 1.5})),
            "planner-r2": ("User: I want something to eat\n",
                           Steering(alpha={"healthiness": -1.0})),
            "planner-r3": ("User: grab me a snack\n", Steering())}
    requests = {who: [(prompt, options, steering) for prompt, options in _request(who)]
                for who, (_, steering) in asks.items()}
    # one by one, as each robot alone would be answered
    sequential = {}
    before = engine.forward_passes
    for who, rows in requests.items():
        sequential[who] = engine.choose_batch(rows, prefix=asks[who][0],
                                              use_prefix_cache=False)
    sequential_passes = engine.forward_passes - before

    # sent at the same moment: the batch waits 0.5 s for all of them to arrive
    batcher = ChooseBatcher(engine.choose_batch, max_rows=64, wait_seconds=0.5)
    answers: dict = {}
    threads = [threading.Thread(target=lambda w=who: answers.__setitem__(w, batcher.submit(
        w, requests[w], prefix=asks[w][0], use_prefix_cache=False))) for who in requests]
    before = engine.forward_passes
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    batched_passes = engine.forward_passes - before
    batcher.close()

    assert batcher.batches == 1 and batcher.largest == 3
    # one batch: two passes (the rows, then their options' tokens) for what took two
    # (plus a prefix pass) per request one by one
    assert batched_passes == 2 and sequential_passes == 9, (batched_passes, sequential_passes)
    for who in requests:
        for alone, together in zip(sequential[who], answers[who]):
            assert alone.options.keys() == together.options.keys()
            for option, p in alone.options.items():
                assert together.options[option] == pytest.approx(p, abs=2e-4), (who, option)
            assert max(alone.options, key=alone.options.get) == max(
                together.options, key=together.options.get)
    # steering reached each row: r1's healthy alpha and r2's unhealthy one disagree
    r1 = answers["planner-r1"][0].options
    r2 = answers["planner-r2"][0].options
    assert r1[" apple"] > r2[" apple"] and r2[" chocolate"] > r1[" chocolate"]
