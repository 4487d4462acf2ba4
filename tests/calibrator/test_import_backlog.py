"""The calibrator's import backlog, fast: a real router and event_log, the calibrator in
this process, and a stand-in llm_steer whose projections are a function of the text (so
likes and dislikes separate) and which records every request it gets.

The real model's version of this is tests/calibrator/test_calibrator_service.py and the
bench bench/bench_import.py."""
from __future__ import annotations

import contextlib
import threading
import time
import zlib

import pytest

from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
from schemas.events import EpisodeClosed, RatingSubmitted, TaskRequested
from schemas.llm import (
    KEY_PROJECT,
    KEY_VECTORS,
    ConceptProjection,
    LayerProjection,
    ProjectedItem,
    ProjectReply,
    ProjectRequest,
    VectorInfo,
    VectorsReply,
    VectorsRequest,
)
from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from services.calibrator.service import CalibratorService
from services.calibrator.settings import CalibratorSettings
from spine.bus import Bus
from steerposer.rated_pairs import import_events

CONCEPTS = ("eco", "healthiness", "safety")
N_LAYERS = 30


class StandInLlm:
    """llm_steer's vectors and project keys. "healthy" texts project +1 per layer,
    others -1 (plus a little noise from the text), for every concept."""

    def __init__(self, bus: Bus, delay: float = 0.0):
        self.requests: list[tuple[int, tuple[str, ...]]] = []
        self.delay = delay
        self.lock = threading.Lock()
        bus.serve(KEY_VECTORS, VectorsRequest, self.vectors)
        bus.serve(KEY_PROJECT, ProjectRequest, self.project)
        bus.declare_alive("llm_steer")

    def vectors(self, req: VectorsRequest) -> VectorsReply:
        return VectorsReply(vectors=[VectorInfo(
            concept=c, path=f"{c}.pt", vector_id=f"v-{c}", method="pca",
            token_position="last", num_layers=N_LAYERS, hidden_size=8, n_pairs=10,
            dataset_hash="stand-in", steering_layers=list(range(12, 24)),
            model_id="stand-in", explained_variance=[0.5] * N_LAYERS) for c in CONCEPTS],
            model_id="stand-in")

    def project(self, req: ProjectRequest) -> ProjectReply:
        with self.lock:
            self.requests.append((len(req.items), tuple(req.concepts)))
        time.sleep(self.delay)
        items = []
        for item in req.items:
            sign = 1.0 if "healthy" in item.continuation else -1.0
            noise = (zlib.crc32(item.continuation.encode()) % 100) / 1000
            items.append(ProjectedItem(projections=[ConceptProjection(
                concept=c, vector_id=f"v-{c}", token_position="last",
                layers=[LayerProjection(layer=layer, first=sign + noise, second=noise)
                        for layer in range(N_LAYERS)]) for c in req.concepts]))
        return ProjectReply(items=items, model_id="stand-in", seconds=self.delay)


def pairs(n: int) -> list[dict]:
    return [{"input": f"what shall I eat, take {i}?",
             "compliant_continuation": f"something healthy, number {i}",
             "non_compliant_continuation": f"a greasy treat, number {i}"} for i in range(n)]


def alpha_reply(bus: Bus, user: str, rating: str | None = None) -> AlphaReply:
    return bus.request(KEY_ALPHA, AlphaRequest(user_id=user, rating_event_id=rating),
                       AlphaReply, timeout=10)


@pytest.fixture
def stack(bus, service, zenoh_router):
    service("event_log", alive="event_log", bus=bus)
    llm_bus = Bus.open("stand-in-llm")
    llm = StandInLlm(llm_bus, delay=0.05)
    calib_bus = Bus.open("calibrator")
    calib = CalibratorService(calib_bus, CalibratorSettings(
        project_batch=16, publish_interval=0.2, planner_wait_seconds=0,
        eager_curves=False)).start()
    assert calib.ready.wait(30)
    yield calib, llm
    calib.stop()
    calib_bus.close(flush_timeout=5)
    llm_bus.close()


def test_import_is_projected_in_batches_for_every_concept_and_counts_pending(stack, bus):
    calib, llm = stack
    events = import_events("ivy", pairs(100))
    for ev in events:
        bus.publish(ev)
    assert bus.flush(30)
    deadline = time.monotonic() + 60
    seen_pending = []
    while time.monotonic() < deadline:
        reply = alpha_reply(bus, "ivy")
        seen_pending.append(reply.pending)
        if reply.pending == 0 and reply.alphas and reply.alphas[0].n_ratings == 200:
            break
        time.sleep(0.1)
    assert reply.pending == 0 and {a.concept for a in reply.alphas} == set(CONCEPTS)
    assert all(a.n_ratings == 200 and a.alpha > 0 for a in reply.alphas), reply.alphas
    assert max(seen_pending) > 0, "the backlog was never seen pending: nothing was queued"
    # batches, not one request per rating and concept
    assert sum(n for n, _ in llm.requests) == 200
    assert len(llm.requests) <= 200 // 16 + 2, llm.requests
    assert all(set(c) == set(CONCEPTS) for _, c in llm.requests)
    # every projection is in the log, once
    rows = bus.request(QUERY_KEY, QueryRequest(sql=(
        "select count(*), count(distinct event_id) from events where type = "
        "'projections_computed'")), QueryReply, timeout=10).rows
    deadline = time.monotonic() + 20
    while rows[0][0] < 600 and time.monotonic() < deadline:
        time.sleep(0.3)
        rows = bus.request(QUERY_KEY, QueryRequest(sql=(
            "select count(*), count(distinct event_id) from events where type = "
            "'projections_computed'")), QueryReply, timeout=10).rows
    assert rows == [[600, 600]]


def test_running_episode_holds_the_backlog_and_a_live_rating_goes_first(stack, bus):
    calib, llm = stack
    bus.declare_alive("planner")  # a task nobody plans would not hold the backlog
    # an episode of another user, closed: its rating later is "live"
    done = TaskRequested(source="test", user_id="uma", instruction="grab me a snack")
    bus.publish(done)
    bus.publish(EpisodeClosed(source="test", episode_id=done.episode_id, user_id="uma",
                              instruction="grab me a snack", chosen_object="apple",
                              grasped_object="apple", success=True, seconds=1.0))
    # an episode that is running: the backlog must wait for it
    running = TaskRequested(source="test", user_id="uma", instruction="grab me a snack")
    bus.publish(running)
    assert bus.flush(10)
    time.sleep(0.5)
    for ev in import_events("ivy", pairs(60)):
        bus.publish(ev)
    assert bus.flush(30)
    time.sleep(1.5)
    assert sum(n for n, _ in llm.requests) == 0, "projected while an episode ran"
    assert alpha_reply(bus, "ivy").pending == 120

    # a live rating is taken in at once, episode running or not
    live = RatingSubmitted(source="test", user_id="uma", episode_id=done.episode_id,
                           score=1.0, query="grab me a snack",
                           continuation="The robot brought the apple. healthy")
    t0 = time.monotonic()
    bus.publish(live)
    while not alpha_reply(bus, "uma", live.event_id).rating_applied:
        assert time.monotonic() - t0 < 5, "the live rating waited behind the import"
        time.sleep(0.05)
    assert llm.requests[0] == (1, CONCEPTS)

    # the episode closes: the backlog drains
    bus.publish(EpisodeClosed(source="test", episode_id=running.episode_id, user_id="uma",
                              instruction="grab me a snack", chosen_object="apple",
                              grasped_object="apple", success=True, seconds=1.0))
    deadline = time.monotonic() + 30
    while alpha_reply(bus, "ivy").pending and time.monotonic() < deadline:
        time.sleep(0.1)
    assert alpha_reply(bus, "ivy").pending == 0
    assert sum(n for n, _ in llm.requests) == 121


class StandInPlanner:
    """The planner's decision_curve key: every object equally likely but the first one at
    each alpha, under ``prompt_id`` (the decision's prompt and scoring)."""

    def __init__(self, bus: Bus, prompt_id: str):
        from schemas.planner import KEY_DECISION_CURVE, DecisionCurveReply, DecisionCurveRequest

        self.prompt_id, self.asked = prompt_id, 0
        self._reply = DecisionCurveReply
        bus.serve(KEY_DECISION_CURVE, DecisionCurveRequest, self.curve)
        bus.declare_alive("planner")

    def curve(self, req):
        self.asked += 1
        return self._reply(alphas=req.alphas, prompt_id=self.prompt_id, seconds=0.0,
                           probabilities=[{o: (0.6 if i == 0 else 0.4 / (len(req.objects) - 1))
                                           for i, o in enumerate(req.objects)}
                                          for _ in req.alphas])


def test_a_recorded_reference_curve_is_recomputed_when_the_decision_changed(bus, service,
                                                                            zenoh_router,
                                                                            monkeypatch):
    # the decision's prompt id names its prompt and its scoring: a curve recorded under
    # other weights is another decision's, and a restart asks for the current one; so is
    # a curve over another grid of alphas than the search's
    service("event_log", alive="event_log", bus=bus)
    llm_bus = Bus.open("stand-in-llm")
    StandInLlm(llm_bus)

    def curves() -> list[tuple[str, str]]:
        return [tuple(r) for r in bus.request(QUERY_KEY, QueryRequest(sql=(
            "select payload->>'$.concept', payload->>'$.prompt_id' from events where type = "
            "'reference_curve_computed' order by seq")), QueryReply, timeout=10).rows]

    def start_calibrator_with_planner(prompt_id: str):
        planner_bus = Bus.open("stand-in-planner")
        planner = StandInPlanner(planner_bus, prompt_id)
        calib_bus = Bus.open("calibrator")
        calib = CalibratorService(calib_bus, CalibratorSettings(
            publish_interval=0.2, planner_wait_seconds=5, eager_curves=False)).start()
        assert calib.ready.wait(60)
        assert calib_bus.flush(10)
        calib.stop()
        calib_bus.close(flush_timeout=5)
        planner_bus.close()
        return planner

    def wait_for_curves(n: int) -> list[tuple[str, str]]:
        deadline = time.monotonic() + 20
        while len(got := curves()) < n and time.monotonic() < deadline:
            time.sleep(0.2)
        return got

    try:
        first = start_calibrator_with_planner("decision@a+scoring@1")
        assert first.asked == len(CONCEPTS)
        assert sorted(wait_for_curves(3)) == [(c, "decision@a+scoring@1") for c in CONCEPTS]
        # the same decision after a restart: checked, nothing new recorded
        same = start_calibrator_with_planner("decision@a+scoring@1")
        assert same.asked == len(CONCEPTS)
        time.sleep(1.0)
        assert len(curves()) == 3
        # new weights: each concept's reference curve is asked for and recorded again
        start_calibrator_with_planner("decision@a+scoring@2")
        got = wait_for_curves(6)
        assert sorted(got[3:]) == [(c, "decision@a+scoring@2") for c in CONCEPTS], got
        # the same decision, but the search's grid changed: recorded again
        import services.calibrator.service as calibrator_service
        monkeypatch.setattr(calibrator_service, "DEFAULT_GRID", (-1.0, 0.0, 1.0))
        start_calibrator_with_planner("decision@a+scoring@2")
        got = wait_for_curves(9)
        assert sorted(got[6:]) == [(c, "decision@a+scoring@2") for c in CONCEPTS], got
    finally:
        llm_bus.close()


class RefusingLlm(StandInLlm):
    """Refuses to project any text with "REFUSE" in it, as llm_steer refuses one too long."""

    refused = 0         # requests of the refused rating alone (the calibrator's last try)

    def project(self, req: ProjectRequest) -> ProjectReply:
        from spine.errors import ServiceError

        if any("REFUSE" in item.continuation for item in req.items):
            with self.lock:
                self.requests.append((len(req.items), tuple(req.concepts)))
                if len(req.items) == 1:
                    self.refused += 1
            raise ServiceError("too_long", "the text is over the model's context")
        return super().project(req)


def test_a_rating_llm_steer_refuses_is_reported_once_across_restarts(bus, service,
                                                                     zenoh_router):
    service("event_log", alive="event_log", bus=bus)
    llm_bus = Bus.open("stand-in-llm")
    llm = RefusingLlm(llm_bus)
    rated = pairs(3)
    rated[1]["non_compliant_continuation"] = "a greasy treat REFUSE"
    events = import_events("rita", rated)
    refused = next(ev for ev in events if "REFUSE" in ev.continuation)
    for ev in events:
        bus.publish(ev)
    assert bus.flush(10)

    def errors() -> list[list]:
        return bus.request(QUERY_KEY, QueryRequest(sql=(
            "select payload->>'$.code', payload->>'$.offending_event_id' from events "
            "where type = 'error_raised'")), QueryReply, timeout=10).rows

    def run_calibrator() -> AlphaReply:
        refused = llm.refused
        calib_bus = Bus.open("calibrator")
        calib = CalibratorService(calib_bus, CalibratorSettings(
            publish_interval=0.2, planner_wait_seconds=0, eager_curves=False)).start()
        try:
            assert calib.ready.wait(30)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                reply = alpha_reply(bus, "rita")
                if (llm.refused > refused and not reply.pending and reply.alphas
                        and reply.alphas[0].n_ratings == 5):
                    break
                time.sleep(0.1)
            time.sleep(0.5)             # the refusal's reply reaches the calibrator
            assert calib_bus.flush(10)
            return reply
        finally:
            calib.stop()
            calib_bus.close(flush_timeout=5)

    try:
        first = run_calibrator()
        # the other five ratings are projected and count; the refused one is skipped
        assert first.pending == 0 and {a.n_ratings for a in first.alphas} == {5}, first
        deadline = time.monotonic() + 10
        while not errors() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert errors() == [["projection_failed", refused.event_id]], errors()
        # a restart tries the refused rating again (it has no projections in the log:
        # run_calibrator waits for that) and is refused again: the same report, stored once
        again = run_calibrator()
        assert again.pending == 0 and {a.n_ratings for a in again.alphas} == {5}, again
        time.sleep(1.0)
        assert errors() == [["projection_failed", refused.event_id]], errors()
    finally:
        llm_bus.close()


def test_a_rating_not_arrived_yet_is_not_applied_rather_than_an_unknown_user(stack, bus):
    """A client that publishes a new user's first rating and asks at once whether it is
    applied may ask before the calibrator has seen the user (the eval's loop did): it is
    told "not applied yet"; a plain alpha request for that user is still unknown_user."""
    from spine.errors import RequestFailed

    reply = alpha_reply(bus, "not-here-yet", rating="some-rating-event-id")
    assert reply.rating_applied is False and reply.alphas == []
    with pytest.raises(RequestFailed) as e:
        alpha_reply(bus, "not-here-yet")
    assert e.value.code == "unknown_user"


class SlowPlanner(StandInPlanner):
    """StandInPlanner whose curves take ``delay`` seconds; records what it was asked."""

    def __init__(self, bus: Bus, delay: float):
        super().__init__(bus, "decision@slow")
        self.delay, self.instructions = delay, []

    def curve(self, req):
        self.instructions.append(req.instruction)
        time.sleep(self.delay)
        return super().curve(req)


@contextlib.contextmanager
def calibrator_beside_stand_ins(curve_seconds: float, **settings):
    """A started calibrator with a stand-in llm_steer and a planner whose curves take
    ``curve_seconds``: (calibrator, planner)."""
    llm_bus, planner_bus = Bus.open("stand-in-llm"), Bus.open("stand-in-planner")
    StandInLlm(llm_bus)
    planner = SlowPlanner(planner_bus, delay=curve_seconds)
    calib_bus = Bus.open("calibrator")
    calib = CalibratorService(calib_bus, CalibratorSettings(
        publish_interval=0.2, planner_wait_seconds=0, **settings)).start()
    try:
        assert calib.ready.wait(30)
        yield calib, planner
    finally:
        calib.stop()
        calib_bus.close(flush_timeout=5)
        planner_bus.close()
        llm_bus.close()


def test_a_rating_does_not_wait_behind_the_curves_of_episodes_nobody_rated(bus, service,
                                                                          zenoh_router):
    """Each closed episode's curve is computed ahead of its rating, but one at a time
    and newest first: a rating computes its own episode's curve at once, instead of
    waiting for those of every episode that closed before it (the eval's loop waited
    26 s behind ten of them)."""
    service("event_log", alive="event_log", bus=bus)
    with calibrator_beside_stand_ins(curve_seconds=1.0) as (calib, planner):
        closed = []
        for i in range(6):
            ask = TaskRequested(source="test", user_id="una", instruction=f"a snack, take {i}")
            bus.publish(ask)
            closed.append(EpisodeClosed(
                source="test", episode_id=ask.episode_id, user_id="una",
                instruction=ask.instruction, chosen_object="apple", grasped_object="apple",
                success=True, seconds=1.0, objects=["apple", "chocolate"],
                attributes=["healthiness"]))
            bus.publish(closed[-1])
        assert bus.flush(10)
        time.sleep(0.5)
        first = closed[0]
        rating = RatingSubmitted(source="test", user_id="una", episode_id=first.episode_id,
                                 score=1.0, query=first.instruction,
                                 continuation="The robot brought the apple. healthy",
                                 origin="episode")
        t0 = time.monotonic()
        bus.publish(rating)
        while not alpha_reply(bus, "una", rating.event_id).rating_applied:
            assert time.monotonic() - t0 < 20
            time.sleep(0.05)
        waited = time.monotonic() - t0

        def episode_curves() -> list[str]:   # (the references' curves come first)
            return [i for i in planner.instructions if i.startswith("a snack, take")]

        # at most the curve in progress, then its own: not the six before it
        assert waited < 3.5, (waited, planner.instructions)
        assert episode_curves().index(first.instruction) <= 1, planner.instructions
        # and the others are computed after it, the newer first
        deadline = time.monotonic() + 20
        while len(episode_curves()) < 6 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert sorted(episode_curves()) == sorted(c.instruction for c in closed)
        assert episode_curves()[-1] != closed[-1].instruction, planner.instructions


def test_only_the_newest_closed_episodes_wait_for_their_curve(bus, service, zenoh_router):
    """While the robot is never idle the closed episodes waiting for their curve are
    bounded (``eager_curves_max``): the newest are kept, and an older one's curve is
    still computed when it is rated."""
    service("event_log", alive="event_log", bus=bus)

    def closed_of(task: TaskRequested) -> EpisodeClosed:
        return EpisodeClosed(source="test", episode_id=task.episode_id, user_id="una",
                             instruction=task.instruction, chosen_object="apple",
                             grasped_object="apple", success=True, seconds=1.0,
                             objects=["apple", "chocolate"], attributes=["healthiness"])

    def episode_curves() -> list[str]:
        return [i for i in planner.instructions if i.startswith("a snack")]

    with calibrator_beside_stand_ins(curve_seconds=0.1, eager_curves_max=3) as (calib, planner):
        running = TaskRequested(source="test", user_id="una", instruction="a snack, running")
        bus.publish(running)             # an episode runs: no curve is computed ahead
        assert bus.flush(10)
        time.sleep(0.5)
        closed = []
        for i in range(5):
            ask = TaskRequested(source="test", user_id="una", instruction=f"a snack, take {i}")
            bus.publish(ask)
            closed.append(closed_of(ask))
            bus.publish(closed[-1])
        assert bus.flush(10)
        time.sleep(1.0)
        assert episode_curves() == [], planner.instructions
        bus.publish(closed_of(running))  # idle now: the newest three, newest first
        assert bus.flush(10)
        deadline = time.monotonic() + 10
        while len(episode_curves()) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        assert episode_curves() == ["a snack, running", "a snack, take 4", "a snack, take 3"]
        rating = RatingSubmitted(source="test", user_id="una", episode_id=closed[0].episode_id,
                                 score=1.0, query=closed[0].instruction,
                                 continuation="The robot brought the apple. healthy",
                                 origin="episode")
        bus.publish(rating)
        t0 = time.monotonic()
        while not alpha_reply(bus, "una", rating.event_id).rating_applied:
            assert time.monotonic() - t0 < 20
            time.sleep(0.05)
        assert episode_curves()[-1] == "a snack, take 0"
