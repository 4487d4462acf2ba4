"""The calibrator as a real process with the event log and llm_steer on the real model:
import, alpha, replay after kill -9, duplicates, bad ratings, held-out validation."""
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schemas.events import RatingSubmitted
from schemas.log import QUERY_KEY, QueryReply, QueryRequest
from tests.conftest import REPO

pytestmark = pytest.mark.slow
STEERPOSER = str(Path(sys.executable).parent / "steerposer")


def cli(*args, timeout=120):
    return subprocess.run([STEERPOSER, *args], capture_output=True, text=True,
                          timeout=timeout, env=os.environ.copy())


def alpha_json(user):
    r = cli("alpha", "--user", user, "--concept", "healthiness", "--json")
    if r.returncode:
        return r, None
    out = json.loads(r.stdout)
    assert out["user_id"] == user and list(out["alpha"]) == ["healthiness"]
    return r, out["concepts"][0]


def wait_alpha(user, n_ratings, timeout=300):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r, a = alpha_json(user)
        if a and a.get("n_ratings") == n_ratings:
            return a
        time.sleep(1.0)
    raise AssertionError(f"alpha for {user} never reached {n_ratings} ratings: {r.stdout} "
                         f"{r.stderr}")


def sql(bus, q):
    return bus.request(QUERY_KEY, QueryRequest(sql=q), QueryReply, timeout=30).rows


def test_calibrator_end_to_end(bus, service, data_dir, steer_engine, model_cache_dir):
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    llm_env = {"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
               "STEERPOSER_LLM_TRAIN_ON_START": "false"}
    service("event_log", alive="event_log", bus=bus)
    service("services.llm_steer", env=llm_env, alive="llm_steer", bus=bus, timeout=600)
    calib = service("services.calibrator", alive="calibrator", bus=bus, timeout=120)

    users = REPO / "datasets" / "users"
    for u in ("hana", "otto"):
        r = cli("ratings", "import", "--user", u, str(users / f"{u}.json"))
        assert r.returncode == 0, r.stderr
    n = 2 * len(json.loads((users / "hana.json").read_text()))
    hana, otto = wait_alpha("hana", n), wait_alpha("otto", n)
    assert hana["alpha"] > 0 > otto["alpha"]
    assert hana["relevant"] and otto["relevant"]
    assert {"layer", "pos", "neg", "score", "strength"} <= set(hana["layers"][0])
    r = cli("alpha", "--user", "hana")  # the human table
    assert r.returncode == 0 and "strength" in r.stdout and "avg" in r.stdout

    # importing the same file again stores nothing new, changes nothing
    assert cli("ratings", "import", "--user", "hana", str(users / "hana.json")).returncode == 0
    time.sleep(2)
    assert alpha_json("hana")[1] == hana
    # a duplicate rating event (same event_id) changes nothing
    dup = RatingSubmitted.model_validate_json(
        sql(bus, "select payload from events where type='rating_submitted' and "
                 "user_id='hana' order by seq limit 1")[0][0])
    bus.publish(dup, wait=10)
    time.sleep(1)
    assert alpha_json("hana")[1] == hana

    # bad ratings: CLI errors, and an error event from the calibrator for a bus rating
    r = cli("rate", "ep-doesnotexist", "--user", "hana", "--score", "like")
    assert r.returncode == 1 and "unknown episode" in r.stderr
    r = cli("rate", "ep-x", "--user", "hana", "--score", "7")
    assert r.returncode == 2
    r = cli("rate", "ep-x", "--user", "hana", "--score", "9", "--stars")
    assert r.returncode == 2 and "between 1 and 5" in r.stderr
    r = cli("alpha", "--user", "nobody")
    assert r.returncode == 1 and "unknown_user" in r.stderr
    r = cli("alpha", "--user", "hana", "--concept", "nonsense")
    assert r.returncode == 1 and "unknown_concept" in r.stderr
    bogus = RatingSubmitted(source="test", user_id="hana", episode_id="ep-nope", score=1)
    bus.publish(bogus, wait=10)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not sql(
            bus, f"select 1 from events where type='error_raised' and "
                 f"payload->>'$.offending_event_id' = '{bogus.event_id}'"):
        time.sleep(0.5)
    err = sql(bus, f"select payload->>'$.code' from events where type='error_raised' and "
                   f"payload->>'$.offending_event_id' = '{bogus.event_id}'")
    assert err == [["unknown_episode"]]
    assert alpha_json("hana")[1] == hana

    # kill -9 and restart: the same alphas, rebuilt from the log without new projections
    n_proj = sql(bus, "select count(*) from events where type='projections_computed'")[0][0]
    assert n_proj == 2 * n
    calib.kill9()
    service("services.calibrator", alive="calibrator", bus=bus, timeout=120)
    assert wait_alpha("hana", n) == hana
    assert wait_alpha("otto", n) == otto
    assert sql(bus, "select count(*) from events where type='projections_computed'")[0][0] == n_proj

    # held-out validation: steering at the learned alpha beats alpha = 0
    results = {}
    for u in ("hana", "otto"):
        r = cli("alpha", "validate", "--user", u, "--json", timeout=900)
        assert r.returncode == 0, r.stderr
        results[u] = json.loads(r.stdout)
        assert results[u]["pairs"] >= 5
        assert results[u]["mean_margin_alpha"] > results[u]["mean_margin_zero"], results[u]
        assert results[u]["prefer_liked_at_alpha"] >= results[u]["prefer_liked_at_zero"]
    print(json.dumps({u: {k: v for k, v in r.items() if k != "details"}
                      for u, r in results.items()}))
