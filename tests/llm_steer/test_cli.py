"""The CLI verbs as a user runs them (subprocesses), in-process and through the service."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.llm_steer.conftest import REPO


def run_cli(args, data_dir, extra_env=None, timeout=300):
    env = {**os.environ, "STEERPOSER_DATA_DIR": str(data_dir),
           "STEERPOSER_LLM_MODEL_CACHE_DIR": str(os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR")
                                                 or REPO / "data" / "models"),
           "STEERPOSER_LLM_THREADS": "1", **(extra_env or {})}
    env.setdefault("STEERPOSER_ZENOH_ROUTER", "tcp/127.0.0.1:9")   # nobody there: in-process
    return subprocess.run([sys.executable, "-m", "steerposer.cli", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def no_router(monkeypatch):
    monkeypatch.setenv("STEERPOSER_ZENOH_ROUTER", "tcp/127.0.0.1:9")


def test_choose_and_vectors_list_in_process(engine, llm_data_dir, no_router):
    r = run_cli(["choose", "For a snack she ate the", "--options", "apple,chocolate",
                 "--alpha", "healthiness=1", "--json"], llm_data_dir)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["options"]) == {"apple", "chocolate"} and not out["remote"]
    assert abs(sum(out["options"].values()) - 1) < 1e-6
    r = run_cli(["vectors", "list", "--json"], llm_data_dir)
    assert r.returncode == 0, r.stderr
    listed = {v["concept"]: v for v in json.loads(r.stdout)["vectors"]}
    assert listed["healthiness"]["vector_id"] == engine.vectors["healthiness"].vector_id
    assert len(listed["healthiness"]["explained_variance"]) == engine.lm.num_layers


def test_train_and_export(engine, llm_data_dir, tmp_path, no_router):
    dataset = tmp_path / "tiny.json"
    dataset.write_text(json.dumps([
        {"input": f"Day {i}: the sky was", "compliant_continuation": "bright and clear",
         "non_compliant_continuation": "dark and grey"} for i in range(4)]))
    r = run_cli(["vectors", "train", "--concept", "sky_test", "--dataset", str(dataset),
                 "--method", "mean_diff", "--json"], llm_data_dir)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["vector"]["concept"] == "sky_test" and out["vector"]["method"] == "mean_diff"
    assert out["published"] is False                      # no bus: saved only
    assert (llm_data_dir / "vectors" / "sky_test.safetensors").is_file()
    gguf_path = tmp_path / "h.gguf"
    r = run_cli(["vectors", "export", "--concept", "healthiness", "--out", str(gguf_path),
                 "--json"], llm_data_dir)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["layers"] == engine.layers and gguf_path.stat().st_size > 0


@pytest.mark.parametrize("args, needle", [
    (["generate", "hi", "--alpha", "healthiness=5"], "alpha_out_of_range"),
    (["generate", "hi", "--alpha", "healthiness"], "CONCEPT=VALUE"),
    (["choose", "hi", "--options", "apple"], "at least two"),
    (["vectors", "train", "--concept", "x", "--dataset", "/nonexistent.json"], "does not exist"),
])
def test_bad_arguments_exit_2_with_a_message(llm_data_dir, args, needle, no_router):
    r = run_cli(args, llm_data_dir)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert needle in r.stderr


def test_cli_uses_the_running_service(engine, zenoh_router, llm_data_dir):
    from services.llm_steer.service import LlmSteerService
    from spine.bus import Bus
    bus = Bus.open("llm_steer")
    try:
        LlmSteerService(engine, bus).start()
        r = run_cli(["generate", "The snack was", "--alpha", "healthiness=1", "--max-new-tokens", "4",
                     "--json"], llm_data_dir, {"STEERPOSER_ZENOH_ROUTER": zenoh_router})
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["remote"] is True and out["alpha"] == {"healthiness": 1.0}
    finally:
        bus.close()


def test_status_line_says_what_was_computed_and_what_was_read():
    from schemas.llm import LlmStatus, ResultCounts
    from steerposer.cli import llm_status_line

    line = llm_status_line(LlmStatus(
        model_id="SmolLM2-135M-Instruct-Q4_1@abc", vectors={"safety": "s", "eco": "e"},
        up_seconds=61.2, choice_rows=ResultCounts(memory=1140, store=20, computed=504),
        projections=ResultCounts(store=3, computed=156), result_store="/m/stats/x"))
    assert line.splitlines()[0] == "llm_steer: SmolLM2-135M-Instruct-Q4_1@abc (vectors eco, safety), up 61 s"
    assert "choose rows: 504 computed, 1,140 from memory, 20 from the result store" in line
    assert "projections: 156 computed, 3 from the result store" in line
    assert line.endswith("the result store is /m/stats/x")
    off = llm_status_line(LlmStatus(model_id="m", up_seconds=1))
    assert off.endswith("no result store (STEERPOSER_LLM_RESULT_STORE=false)")
