"""A planner started again is still warm: the programs the real model wrote before the
restart answer the same request from <data_dir>/lmp_cache, with the same code, and no
model call for them (real event_log, llm_steer on the default model, sim and planner
processes on a loopback router)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from schemas.log import QUERY_KEY, QueryReply, QueryRequest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]


def _ask(*argv: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "steerposer.cli", "ask", *argv, "--json",
                          "--timeout", "600"], capture_output=True, text=True, timeout=700)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def _programs(bus, episode_id: str) -> list[tuple]:
    """(lmp, query, code, new tokens) of the episode's code LMP calls, in order."""
    sql = ("select payload->>'$.lmp', payload->>'$.query', payload->>'$.code', "
           "cast(payload->>'$.new_tokens' as integer) from events where type = "
           f"'lmp_code_generated' and episode_id = '{episode_id}' and "
           "payload->>'$.lmp' != 'decision' order by seq")
    return [tuple(r) for r in bus.request(QUERY_KEY, QueryRequest(sql=sql), QueryReply,
                                          timeout=30).rows]


def test_a_restarted_planner_answers_a_repeated_request_from_its_saved_programs(
        bus, service, data_dir, steer_engine, model_cache_dir):
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    service("event_log", alive="event_log", bus=bus)
    service("services.llm_steer", env={"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
                                       "STEERPOSER_LLM_TRAIN_ON_START": "false"},
            alive="llm_steer", bus=bus, timeout=900)
    service("services.sim", alive="sim", bus=bus, timeout=120)
    planner = service("services.planner", alive="planner", bus=bus, timeout=120)

    first = _ask("--user", "rita", "grab me a snack", "--seed", "5")
    assert first["success"], first
    planner.stop()
    saved = sorted((data_dir / "lmp_cache").glob("*.json"))
    assert saved, "the planner saved no program"

    again_planner = service("services.planner", alive="planner", bus=bus, timeout=120)
    again = _ask("--user", "rita", "grab me a snack", "--seed", "5")
    assert again["success"] and again["object"] == first["object"], (first, again)
    assert again_planner.alive

    before, after = _programs(bus, first["episode_id"]), _programs(bus, again["episode_id"])
    assert before and any(tokens > 0 for *_, tokens in before), before
    # the same programs, none of them written by the model again
    assert [p[:3] for p in after] == [p[:3] for p in before]
    assert all(tokens == 0 for *_, tokens in after), after
    assert sorted((data_dir / "lmp_cache").glob("*.json")) == saved
