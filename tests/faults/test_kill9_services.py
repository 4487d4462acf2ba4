"""kill -9 each service in turn during a stream of episodes and ratings (issue 8, item 1).

Real processes: event_log, llm_steer (the real model), sim (PyBullet), calibrator. The
test plays the planner and the users: each round opens an episode per user
(TaskRequested), resets the sim for it, closes it (EpisodeClosed) and rates it
(RatingSubmitted). Between rounds one service after another is killed with SIGKILL,
the stream goes on while it is down, and it is restarted.

Then: every event the log acknowledged is stored, each once; every rating counts once
in the calibrator's alpha; and a calibrator started afresh from the log (a clean replay)
gives exactly the same alphas. (The planner is not in the rotation: it was being built
when this was written; the test plays its part.)
"""
import json
import shutil
import threading
import time

import pytest

from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
from schemas.events import EpisodeClosed, RatingSubmitted, TaskRequested
from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from schemas.sim import RESET_KEY, ResetReply, ResetRequest
from spine.bus import Bus
from spine.errors import RequestFailed, Unavailable
from tests.faults.liveliness import wait_gone

pytestmark = pytest.mark.slow
USERS = {"hana-f": ("apple", "chocolate"), "otto-f": ("chocolate", "apple")}  # likes, dislikes
ROUNDS_PER_PHASE = 3


def sql(bus, q):
    return bus.request(QUERY_KEY, QueryRequest(sql=q, max_rows=100_000), QueryReply,
                       timeout=30).rows


def alphas(bus):
    out = {}
    for user in USERS:
        reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user, concept="healthiness"),
                            AlphaReply, timeout=30)
        out[user] = [a.model_dump(exclude={"event_id", "ts", "source"}) for a in reply.alphas]
    return out


def wait_n_ratings(bus, n, timeout=300):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            last = alphas(bus)
            if all(a and a[0]["n_ratings"] == n for a in last.values()):
                return last
        except (Unavailable, RequestFailed, TimeoutError) as e:
            last = str(e)
        time.sleep(1.0)
    raise AssertionError(f"alphas never reached {n} ratings per user: {last}")


def test_kill9_each_service_in_turn(bus, service, data_dir, steer_engine, model_cache_dir):
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    envs = {
        "event_log": {"STEERPOSER_LOG_ROLL_SECONDS": "1"},
        "services.llm_steer": {"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
                               "STEERPOSER_LLM_TRAIN_ON_START": "false",
                               "STEERPOSER_LLM_THREADS": "1"},
        "services.sim": {"STEERPOSER_SIM_RECORD": "false"},
        "services.calibrator": {"STEERPOSER_CALIBRATOR_LLM_WAIT_SECONDS": "60"},
    }
    alive_name = {"event_log": "event_log", "services.llm_steer": "llm_steer",
                  "services.sim": "sim", "services.calibrator": "calibrator"}

    def start(module, timeout=600):
        return service(module, env=envs[module], alive=alive_name[module], bus=bus,
                       timeout=timeout)

    procs = {m: start(m) for m in envs}
    driver = Bus.open("driver", retry_base=0.3, retry_cap=1.0)
    try:
        run_rotation(bus, driver, procs, start)
    finally:
        driver.close()


def run_rotation(bus, driver, procs, start):
    acked: set[str] = set()
    lock = threading.Lock()

    def on_ack(ids):
        with lock:
            acked.update(ids)

    driver.on_ack = on_ack
    published: list[str] = []
    sim_unavailable = []

    def play_round(i):
        for user, (likes, dislikes) in USERS.items():
            task = TaskRequested(source="driver", user_id=user, instruction="grab me a snack")
            driver.publish(task)
            try:
                driver.request(RESET_KEY, ResetRequest(seed=i, episode_id=task.episode_id),
                               ResetReply, timeout=30, grace=0.5)
            except Unavailable:  # the sim is down: at once, not after a timeout
                sim_unavailable.append(task.episode_id)
            obj = likes if i % 2 == 0 else dislikes
            closed = EpisodeClosed(source="driver", episode_id=task.episode_id, user_id=user,
                                   instruction=task.instruction, chosen_object=obj,
                                   grasped_object=obj, success=True)
            rating = RatingSubmitted(source="driver", user_id=user, episode_id=task.episode_id,
                                     score=1 if obj == likes else -1, query=task.instruction,
                                     continuation=f"The robot brought the {obj}.")
            for ev in (closed, rating):
                driver.publish(ev)
            published.extend([task.event_id, closed.event_id, rating.event_id])

    rounds = 0
    for _ in range(ROUNDS_PER_PHASE):
        play_round(rounds)
        rounds += 1
    kills = []
    for module in ("event_log", "services.calibrator", "services.sim", "services.llm_steer"):
        procs[module].kill9()
        kills.append(module)
        for _ in range(ROUNDS_PER_PHASE):  # the stream goes on while it is down
            play_round(rounds)
            rounds += 1
        with lock:
            acked_before_restart = set(acked)
        procs[module] = start(module)
        for _ in range(ROUNDS_PER_PHASE):
            play_round(rounds)
            rounds += 1
        assert driver.flush(120), f"{driver.pending} events unacknowledged after {module}"
        stored = {r[0] for r in sql(bus, "select event_id from events where source='driver'")}
        assert acked_before_restart <= stored, f"acknowledged events lost with {module}"

    assert driver.flush(60)
    n_per_user = rounds
    # 1. nothing acknowledged lost, nothing stored twice
    n, distinct = sql(bus, "select count(*), count(distinct event_id) from events")[0]
    assert n == distinct
    stored = {r[0] for r in sql(bus, "select event_id from events where source='driver'")}
    assert acked >= set(published) and set(published) <= stored
    assert len(stored) == len(published) == 3 * len(USERS) * rounds
    assert sim_unavailable, "the sim's downtime should have been seen by the driver"

    # 2. every rating counts once
    live = wait_n_ratings(bus, n_per_user)
    proj = sql(bus, "select payload->>'$.rating_event_id', payload->>'$.concept', "
                    "payload->>'$.vector_id', count(*) from events "
                    "where type='projections_computed' group by 1, 2, 3")
    ratings = {r[0] for r in sql(bus, "select event_id from events "
                                      "where type='rating_submitted'")}
    assert {r[0] for r in proj} == ratings, "a rating without projections"
    duplicate_projections = sum(r[-1] - 1 for r in proj)
    assert duplicate_projections == 0, "a rating projected twice for the same vector"

    # 3. the same alphas from a clean replay: a new calibrator, nothing but the log
    procs["services.calibrator"].kill9()
    wait_gone(bus, "calibrator")
    procs["services.calibrator"] = start("services.calibrator")
    replayed = wait_n_ratings(bus, n_per_user)
    assert replayed == live
    hana, otto = (live[u][0]["alpha"] for u in USERS)
    assert hana > 0 > otto, live
    print("\nFAULTS " + json.dumps({
        "killed": kills, "rounds": rounds, "events_published": len(published),
        "acknowledged": len(acked & set(published)), "lost": len(set(published) - stored),
        "duplicates": n - distinct, "duplicate_projections": duplicate_projections,
        "sim_unavailable_replies": len(sim_unavailable),
        "alpha": {u: live[u][0]["alpha"] for u in USERS}, "replay_equal": replayed == live}))


def test_ratings_while_llm_steer_is_down_count_once_it_is_back(
        bus, service, data_dir, steer_engine, model_cache_dir):
    """The calibrator used to ask llm_steer on every live rating, each time waiting the
    bus's 1 s grace for a server that was gone: 30 ratings stalled it 30 s. And ratings
    that arrived while llm_steer was down only counted after the next rating came."""
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    llm_env = {"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
               "STEERPOSER_LLM_TRAIN_ON_START": "false", "STEERPOSER_LLM_THREADS": "1"}
    service("event_log", alive="event_log", bus=bus)
    llm = service("services.llm_steer", env=llm_env, alive="llm_steer", bus=bus, timeout=600)
    service("services.calibrator", alive="calibrator", bus=bus,
            env={"STEERPOSER_CALIBRATOR_LLM_RETRY_SECONDS": "1"})

    def rate(i):
        liked = i % 2 == 0
        bus.publish(RatingSubmitted(
            source="test", user_id="pat", origin="import", score=1 if liked else -1,
            query=f"I would like a snack number {i}.",
            continuation="Here is a fresh apple." if liked else "Here is a chocolate bar."))

    def n_ratings():
        try:
            a = bus.request(KEY_ALPHA, AlphaRequest(user_id="pat", concept="healthiness"),
                            AlphaReply, timeout=10).alphas
            return a[0].n_ratings if a else 0
        except RequestFailed:
            return 0

    for i in range(8):
        rate(i)
    assert bus.flush(30)
    deadline = time.monotonic() + 120
    while n_ratings() != 8 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert n_ratings() == 8

    llm.kill9()
    wait_gone(bus, "llm_steer")
    for i in range(8, 38):
        rate(i)
    marker = TaskRequested(source="test", user_id="newcomer", instruction="hello")
    bus.publish(marker)
    assert bus.flush(30)
    t = time.monotonic()
    while time.monotonic() - t < 60:  # the calibrator's loop reaches the marker...
        try:
            bus.request(KEY_ALPHA, AlphaRequest(user_id="newcomer"), AlphaReply, timeout=10)
            break
        except RequestFailed as e:
            assert e.code == "unknown_user", e
            time.sleep(0.2)
    behind = time.monotonic() - t
    assert behind < 10, f"the calibrator took {behind:.0f}s for 30 ratings without llm_steer"
    assert n_ratings() == 8  # no projections yet: those ratings wait

    service("services.llm_steer", env=llm_env, alive="llm_steer", bus=bus, timeout=600)
    deadline = time.monotonic() + 120  # ...and no new rating is needed to count them
    while n_ratings() != 38 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert n_ratings() == 38
    print(f"\nFAULTS calibrator behind by {behind:.1f}s after 30 ratings with llm_steer down")
