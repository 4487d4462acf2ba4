"""Live deliveries are not in log order; the calibrator's alphas must not depend on it.

Each event type is its own subscription, and Zenoh does not order deliveries across
subscriptions: a rating could reach the calibrator before the TaskRequested of the
episode it rates, be rejected as "unknown episode", and count on a later replay (which
reads the log in order) but not live. Found by bench/bench_soak.py (84 of 200 ratings).
Real event_log and calibrator processes; the test publishes what llm_steer would.
"""
import time

from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
from schemas.events import (
    ProjectionsComputed,
    RatingSubmitted,
    SteeringVectorTrained,
    TaskRequested,
)
from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from spine.errors import RequestFailed
from tests.faults.liveliness import wait_gone

USERS = ["ann", "bob", "cy", "dee"]
EPISODES_PER_USER = 40


def alpha_of(bus, user):
    try:
        a = bus.request(KEY_ALPHA, AlphaRequest(user_id=user, concept="healthiness"),
                        AlphaReply, timeout=10).alphas
    except RequestFailed:
        return None
    return a[0].model_dump(include={"alpha", "n_ratings", "relevant", "layers"}) if a else None


def wait_all(bus, n, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = {u: alpha_of(bus, u) for u in USERS}
        if all(g and g["n_ratings"] == n for g in got.values()):
            return got
        time.sleep(0.5)
    raise AssertionError(f"not every rating counted: {got}")


def rated_episode(user: str, i: int, k: int):
    """The i-th episode of the k-th user, its rating (liked every other time) and the
    projections llm_steer would give it on vector v1."""
    task = TaskRequested(source="test", user_id=user, instruction="grab me a snack")
    liked = (i + k) % 2 == 0
    rating = RatingSubmitted(source="test", user_id=user, episode_id=task.episode_id,
                             score=1 if liked else -1, query=task.instruction,
                             continuation="apple" if liked else "chocolate")
    proj = ProjectionsComputed(
        source="calibrator", user_id=user, rating_event_id=rating.event_id,
        concept="healthiness", vector_id="v1", layer_ids=list(range(30)),
        first=[(1.0 if liked else -1.0) * (1 + k) + 0.01 * i] * 30)
    return task, rating, proj


def test_ratings_that_overtake_their_episode_still_count_and_match_a_replay(bus, service):
    service("event_log", alive="event_log", bus=bus)
    bus.publish(SteeringVectorTrained(source="llm_steer", concept="healthiness",
                                      vector_id="v1", path="-", method="pca", model_id="m",
                                      num_layers=30, hidden_size=576, token_position="last",
                                      dataset_hash="-", n_pairs=1), wait=10)
    calib = service("services.calibrator", alive="calibrator", bus=bus,
                    env={"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0"})
    for i in range(EPISODES_PER_USER):
        for k, user in enumerate(USERS):
            task, rating, proj = rated_episode(user, i, k)
            for ev in (task, proj, rating):  # as fast as they go
                bus.publish(ev)
    assert bus.flush(60)
    live = wait_all(bus, EPISODES_PER_USER)
    errors = bus.request(QUERY_KEY, QueryRequest(
        sql="select count(*) from events where type='error_raised'"), QueryReply,
        timeout=10).rows[0][0]
    assert errors == 0
    calib.kill9()
    wait_gone(bus, "calibrator")
    service("services.calibrator", alive="calibrator", bus=bus,
            env={"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0"})
    assert wait_all(bus, EPISODES_PER_USER) == live


def test_a_rating_the_log_stored_before_its_episode_counts_on_replay(bus, service):
    """After an event_log outage, publishers retransmit what it missed in any order, so
    the log can hold a rating before the TaskRequested of its episode (seen in the
    kill -9 rotation's CI run: one rating of 54 never counted). A calibrator that
    starts on such a log counts it."""
    service("event_log", alive="event_log", bus=bus)
    bus.publish(SteeringVectorTrained(source="llm_steer", concept="healthiness",
                                      vector_id="v1", path="-", method="pca", model_id="m",
                                      num_layers=30, hidden_size=576, token_position="last",
                                      dataset_hash="-", n_pairs=1), wait=10)
    users = USERS[:2]
    for i in range(3):
        for k, user in enumerate(users):
            task, rating, proj = rated_episode(user, i, k)
            for ev in (rating, proj, task):   # each stored before the next is sent
                bus.publish(ev, wait=10)
    order = bus.request(QUERY_KEY, QueryRequest(sql=(
        "select type from events where type in ('rating_submitted', 'task_requested') "
        "order by seq")), QueryReply, timeout=10).rows
    assert [r[0] for r in order[:2]] == ["rating_submitted", "task_requested"]
    service("services.calibrator", alive="calibrator", bus=bus,
            env={"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0"})
    for user in users:
        deadline = time.monotonic() + 30
        got = alpha_of(bus, user)
        while (got is None or got["n_ratings"] != 3) and time.monotonic() < deadline:
            time.sleep(0.3)
            got = alpha_of(bus, user)
        assert got is not None and got["n_ratings"] == 3, (user, got)


def test_a_rating_of_an_episode_that_never_comes_is_still_rejected(bus, service):
    service("event_log", alive="event_log", bus=bus)
    service("services.calibrator", alive="calibrator", bus=bus,
            env={"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "0",
                 "STEERPOSER_CALIBRATOR_EPISODE_WAIT_SECONDS": "1"})
    bogus = RatingSubmitted(source="test", user_id="ann", episode_id="ep-never", score=1)
    bus.publish(bogus, wait=10)
    deadline = time.monotonic() + 20
    rows = []
    while time.monotonic() < deadline and not rows:
        rows = bus.request(QUERY_KEY, QueryRequest(sql=(
            "select payload->>'$.code' from events where type='error_raised' and "
            f"payload->>'$.offending_event_id' = '{bogus.event_id}'")), QueryReply,
            timeout=10).rows
        time.sleep(0.3)
    assert rows == [["unknown_episode"]]
