"""Hostile input (issue 8, item 2): every queryable and every event type fuzzed with
malformed, oversized and type-confused payloads, against the real services.

What must hold for every case:
- queryables: an answer within the timeout (no hang); an error reply is JSON with a code
  and is never "internal" (a handler that crashed); an ok reply parses as the reply
  model; payloads that are not even a JSON object are refused as "bad_request";
- events: the event log accounts for every payload: stored as the event it is, or
  recorded as an ``error_raised`` with the id derived from the payload;
- afterwards every service process is alive and still answers a good request.

The case counts (printed as ``FUZZ {...}``) go into docs/reliability.md.
"""
from __future__ import annotations

import json
import os
import time

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from event_log.store import EVENTS_KEY_RE, error_for
from schemas.calibrator import (
    KEY_ALPHA,
    KEY_VALIDATE,
    AlphaReply,
    AlphaRequest,
    ValidateReply,
)
from schemas.events import (
    EVENT_TYPES,
    AlphaUpdated,
    DecisionCurveComputed,
    EpisodeClosed,
    ErrorRaised,
    EventError,
    LmpCodeGenerated,
    OutcomeRecorded,
    ProjectionsComputed,
    RatingSubmitted,
    ReferenceCurveComputed,
    SteeringVectorTrained,
    TaskRequested,
    TrajectoryPlanned,
    parse_event,
)
from schemas.llm import ChooseReply, ChooseRequest, GenerateReply, ProjectReply, VectorsReply
from schemas.log import (
    QUERY_KEY,
    REPLAY_KEY,
    STATUS_KEY,
    LogStatus,
    QueryReply,
    QueryRequest,
    ReplayChunk,
    StatusRequest,
)
from schemas.sim import (
    CLOSE_EPISODE_KEY,
    EXECUTE_KEY,
    OBSERVE_KEY,
    RESET_KEY,
    CloseEpisodeReply,
    ExecuteReply,
    ObserveReply,
    ResetReply,
    ResetRequest,
)
from spine.bus import MAX_REQUEST_BYTES
from spine.errors import RequestFailed
from tests.security.fuzzing import garbage, hostile, oversized, raw_query

QUERY_TIMEOUT = 60.0
FUZZ_SETTINGS = dict(deadline=None, database=None, derandomize=False,
                     phases=[Phase.generate],  # no shrinking: a failure prints its case
                     suppress_health_check=list(HealthCheck))


class Queryable(BaseModel):
    key: str
    reply: type[BaseModel]
    base: dict           # a valid request, the seed of the mutations
    fields: tuple[str, ...] = ()   # optional fields worth setting to hostile values
    cases: int


CHEAP = [
    Queryable(key=QUERY_KEY, reply=QueryReply, base={"sql": "select count(*) from events"},
              fields=("max_rows",), cases=1000),
    Queryable(key=REPLAY_KEY, reply=ReplayChunk, base={"types": ["rating_submitted"]},
              fields=("user_id", "episode_id", "since", "until", "after_seq", "limit", "chunk"),
              cases=700),
    Queryable(key=STATUS_KEY, reply=LogStatus, base={}, cases=500),
    Queryable(key=KEY_ALPHA, reply=AlphaReply, base={"user_id": "fuzz-user"},
              fields=("concept",), cases=900),
    Queryable(key=KEY_VALIDATE, reply=ValidateReply, base={"user_id": "fuzz-user"},
              fields=("concept", "train_fraction", "seed"), cases=600),
    Queryable(key=RESET_KEY, reply=ResetReply, base={"seed": 3}, fields=("scene", "episode_id"),
              cases=500),
    Queryable(key=OBSERVE_KEY, reply=ObserveReply, base={"names": ["apple"], "max_points": 16},
              fields=("include_occupancy", "episode_id"), cases=700),
    Queryable(key=EXECUTE_KEY, reply=ExecuteReply,
              base={"episode_id": "ep-fuzz", "waypoints": [{"position": [0.45, 0.0, 0.35]}]},
              cases=300),
    Queryable(key=CLOSE_EPISODE_KEY, reply=CloseEpisodeReply, base={"episode_id": "ep-fuzz"},
              cases=300),
]


def check_replies(q: Queryable, raw: bytes, replies: list[tuple[str, bytes]], tally: dict):
    assert replies, f"{q.key}: no reply within {QUERY_TIMEOUT}s to {raw[:200]!r}"
    for kind, payload in replies:
        if kind == "ok":
            q.reply.model_validate_json(payload)
            tally["ok"] += 1
        else:
            body = json.loads(payload)
            assert body["code"] != "internal", f"{q.key} crashed on {raw[:300]!r}: {body}"
            assert body["message"], body
            tally["refused"] += 1
            tally["codes"][body["code"]] = tally["codes"].get(body["code"], 0) + 1


def is_json_object(raw: bytes) -> bool:
    try:
        return isinstance(json.loads(raw), dict)
    except (ValueError, RecursionError):
        return False


def fuzz_queryable(session, q: Queryable, tally: dict) -> None:
    @settings(max_examples=q.cases, **FUZZ_SETTINGS)
    @given(raw=hostile(q.base, q.fields))
    def case(raw: bytes) -> None:
        replies = raw_query(session, q.key, raw, QUERY_TIMEOUT)
        check_replies(q, raw, replies, tally)
        if not is_json_object(raw) and raw.strip():
            assert replies[0][0] == "err" and json.loads(replies[0][1])["code"] == "bad_request"
        tally["cases"] += 1

    case()
    for raw in oversized(MAX_REQUEST_BYTES):
        replies = raw_query(session, q.key, raw, QUERY_TIMEOUT)
        check_replies(q, raw, replies, tally)
        assert json.loads(replies[0][1])["code"] == "too_large"
        tally["cases"] += 1


@pytest.fixture
def running(bus, service):
    env = {"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0", "STEERPOSER_SIM_RECORD": "false"}
    procs = [service("event_log", alive="event_log", bus=bus),
             service("services.sim", alive="sim", bus=bus, env=env),
             service("services.calibrator", alive="calibrator", bus=bus, env=env)]
    return procs


def test_fuzz_every_cheap_queryable(bus, running):
    tallies = {}
    t0 = time.monotonic()
    for q in CHEAP:
        tally = tallies[q.key] = {"cases": 0, "ok": 0, "refused": 0, "codes": {}}
        fuzz_queryable(bus.session, q, tally)
        assert tally["cases"] >= q.cases, tally
    for p in running:
        assert p.alive, p.output()[-3000:]
        assert "Traceback" not in p.output(), p.output()[-3000:]
    # and they still serve good requests
    assert bus.request(STATUS_KEY, StatusRequest(), LogStatus, timeout=10).events >= 0
    assert bus.request(RESET_KEY, ResetRequest(seed=1), ResetReply, timeout=60).objects
    total = sum(t["cases"] for t in tallies.values())
    print("\nFUZZ " + json.dumps({"queryables": {k: {x: t[x] for x in ("cases", "ok", "refused")}
                                                 for k, t in tallies.items()},
                                  "cases": total, "crashes": 0,
                                  "seconds": round(time.monotonic() - t0, 1)}))


# --------------------------------------------------------------------------------------
# Events
# --------------------------------------------------------------------------------------
def event_bases() -> dict[str, dict]:
    samples = [
        TaskRequested(source="fuzz", user_id="fuzz-user", instruction="grab me a snack"),
        LmpCodeGenerated(source="fuzz", episode_id="ep-f", lmp="planner", prompt_id="p",
                         query="q", code="composer('grasp the apple')"),
        TrajectoryPlanned(source="fuzz", episode_id="ep-f",
                          waypoints=[{"position": (0.4, 0.0, 0.3)}]),
        OutcomeRecorded(source="fuzz", episode_id="ep-f", completed=True, grasped_object="apple"),
        EpisodeClosed(source="fuzz", episode_id="ep-f", user_id="fuzz-user", instruction="x",
                      success=True),
        RatingSubmitted(source="fuzz", user_id="fuzz-user", score=1, origin="import"),
        ProjectionsComputed(source="fuzz", user_id="fuzz-user", rating_event_id="r" * 10,
                            concept="healthiness", vector_id="v1", layer_ids=[1, 2],
                            first=[0.1, 0.2]),
        DecisionCurveComputed(source="fuzz", episode_id="ep-f", user_id="fuzz-user",
                              concept="healthiness", vector_id="v1", prompt_id="d",
                              alphas=[-1.0, 1.0], objects=["apple", "pasta"],
                              probabilities=[[0.3, 0.7], [0.8, 0.2]]),
        ReferenceCurveComputed(source="fuzz", concept="healthiness", vector_id="v1",
                               prompt_id="d", reference_id="r", instruction="bring a snack",
                               objects=["apple", "pasta"], levels=[0.95, 0.45],
                               alphas=[-1.0, 1.0], probabilities=[[0.3, 0.7], [0.8, 0.2]]),
        AlphaUpdated(source="fuzz", user_id="fuzz-user", concept="healthiness", alpha=0.5,
                     n_ratings=3),
        SteeringVectorTrained(source="fuzz", concept="healthiness", vector_id="v1", path="p",
                              method="pca", model_id="m", num_layers=30, hidden_size=576,
                              token_position="last", dataset_hash="h", n_pairs=10),
        ErrorRaised(source="fuzz", code="x", message="y"),
    ]
    assert {s.type for s in samples} == set(EVENT_TYPES)
    return {s.type: json.loads(s.model_dump_json()) for s in samples}


def expected_id(raw: bytes, key: str) -> str:
    """The id the log must hold for this payload: the event's, or its error's."""
    try:
        event = parse_event(raw)
        m = EVENTS_KEY_RE.match(key)
        if m and m.group(1) == event.type:
            return event.event_id
    except EventError:
        pass
    return error_for(raw, key, "").event_id


@st.composite
def event_case(draw, bases: dict[str, dict]):
    etype = draw(st.sampled_from(sorted(bases)))
    raw = draw(st.one_of(garbage, hostile(bases[etype], tuple(bases[etype]))))
    key_type = etype if draw(st.integers(0, 9)) else draw(st.sampled_from(sorted(bases)))
    suffix = draw(st.sampled_from(["fuzz-user", "ep-f", "x", "a/b", "_"]))
    return f"steerposer/events/{key_type}/{suffix}", raw


def test_fuzz_every_event_type(bus, running):
    bases = event_bases()
    sent: list[tuple[str, bytes]] = []

    @settings(max_examples=int(os.environ.get("FUZZ_EVENTS", 5000)), **FUZZ_SETTINGS)
    @given(case=event_case(bases))
    def case(case):
        key, raw = case
        bus.publish_raw(key, raw)
        sent.append((key, raw))

    t0 = time.monotonic()
    case()
    for raw in oversized(1_000_000):  # over the event size limit
        bus.publish_raw("steerposer/events/rating_submitted/x", raw)
        sent.append(("steerposer/events/rating_submitted/x", raw))
    expected = {expected_id(raw, key) for key, raw in sent}

    def stored() -> set[str]:
        rows = bus.request(QUERY_KEY, QueryRequest(
            sql="select event_id from events where source <> 'calibrator'", max_rows=100_000),
            QueryReply, timeout=30).rows
        return {r[0] for r in rows}

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not expected <= (have := stored()):
        time.sleep(0.5)
    missing = expected - have
    assert not missing, (f"{len(missing)} payloads neither stored nor recorded as errors, "
                         "e.g. " + repr([(k, r[:400]) for k, r in sent
                                         if expected_id(r, k) in missing][:3]))
    assert have == expected, f"unexpected events: {sorted(have - expected)[:5]}"
    errors = bus.request(QUERY_KEY, QueryRequest(
        sql="select count(*) from events where type='error_raised' and source='event_log'"),
        QueryReply, timeout=30).rows[0][0]
    for p in running:
        assert p.alive, p.output()[-3000:]
        assert "Traceback" not in p.output(), p.output()[-3000:]
    with pytest.raises(RequestFailed) as e:  # the calibrator's loop survived it all
        bus.request(KEY_ALPHA, AlphaRequest(user_id="nobody-at-all"), AlphaReply, timeout=10)
    assert e.value.code == "unknown_user"
    print("\nFUZZ " + json.dumps({"event_cases": len(sent), "distinct_payloads": len(expected),
                                  "recorded_errors": errors,
                                  "stored_events": len(expected) - errors, "crashes": 0,
                                  "seconds": round(time.monotonic() - t0, 1)}))


# --------------------------------------------------------------------------------------
# llm_steer: the real model, served in this process (the session's engine is shared with
# the other model tests, so no second model load). Fewer cases: valid-shaped ones run it.
# --------------------------------------------------------------------------------------
LLM = [
    Queryable(key="steerposer/llm/generate", reply=GenerateReply,
              base={"prompt": "Hi", "max_new_tokens": 2},
              fields=("prompts", "steering", "row_steering", "chat", "system", "history",
                      "prefix", "temperature", "top_p", "top_k", "seed", "stop", "options"),
              cases=200),
    Queryable(key="steerposer/llm/choose", reply=ChooseReply,
              base={"prompt": "Pick:", "options": ["apple", "chocolate"]},
              fields=("steering", "chat", "system", "history", "prefix"), cases=200),
    Queryable(key="steerposer/llm/project", reply=ProjectReply,
              base={"items": [{"query": "q", "continuation": "c"}], "concepts": ["healthiness"]},
              fields=("token_position", "layers"), cases=200),
    Queryable(key="steerposer/llm/vectors", reply=VectorsReply, base={"action": "list"},
              fields=("concept", "pairs", "method", "token_position", "pairing"), cases=200),
]


@pytest.mark.slow
def test_fuzz_llm_steer_queryables(zenoh_router, steer_engine):
    from services.llm_steer.service import LlmSteerService
    from spine.bus import Bus

    server = Bus.open("llm_steer", durable=False)
    client = Bus.open("fuzz", durable=False)
    try:
        LlmSteerService(steer_engine, server).start()
        assert client.wait_alive("llm_steer", timeout=10)
        tallies = {}
        t0 = time.monotonic()
        for q in LLM:
            tally = tallies[q.key] = {"cases": 0, "ok": 0, "refused": 0, "codes": {}}
            fuzz_queryable(client.session, q, tally)
        assert client.request("steerposer/llm/choose", ChooseRequest(
            prompt="Pick:", options=["apple", "pasta"]), ChooseReply, timeout=60).scores
        print("\nFUZZ " + json.dumps({"queryables": {k: {x: t[x] for x in ("cases", "ok", "refused")}
                                                     for k, t in tallies.items()},
                                      "cases": sum(t["cases"] for t in tallies.values()),
                                      "crashes": 0, "seconds": round(time.monotonic() - t0, 1)}))
    finally:
        client.close()
        server.close()
