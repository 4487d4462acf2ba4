"""A tiny evaluation end to end on the real system: the eval starts event_log, llm_steer
(the real default model), sim (real PyBullet), calibrator and planner itself, runs a
3-alpha sweep and the users experiment for one user through the bus, reads Table II's
data, and the report's numbers are checked against runs.parquet.

Slow (the model runs on CPU): a few minutes, most of it the first, cold LMP calls.
"""
import json
import shutil
from pathlib import Path

import pytest

from tests.eval.report_check import check, read_rows

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def system_env(zenoh_router, data_dir, monkeypatch, model_cache_dir, steer_engine):
    # the de-quantized model and the session's built-in healthiness vector are shared
    # between tests (the eval's own training of a missing vector is what
    # test_ensure_vector_trains_the_builtin covers)
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    monkeypatch.setenv("STEERPOSER_LLM_MODEL_CACHE_DIR", str(model_cache_dir))
    monkeypatch.setenv("STEERPOSER_LLM_TRAIN_ON_START", "false")
    monkeypatch.setenv("STEERPOSER_CLI_FLUSH", "30")
    return data_dir


@pytest.mark.timeout(1500)
def test_tiny_evaluation_end_to_end_report_matches_runs(system_env, tmp_path, capsys):
    from steerposer.cli import main

    out = tmp_path / "results"
    code = main(["eval", "all", "--runs", "1", "--alphas=-2,0,2", "--users", "hana",
                 "--phrasings", "1", "--loop-train", "1", "--loop-test", "1",
                 "--loop-favourites", "chocolate",
                 "--out", str(out), "--json", "--no-progress",
                 "--episode-timeout", "600"])
    printed = capsys.readouterr()
    assert code == 0, printed.err[-3000:]
    result = json.loads(printed.out)
    assert result["report"] == str(out / "report.md")

    runs = read_rows(out / "runs.parquet")
    md = (out / "report.md").read_text()
    assert len(runs) == 3 + 3                  # 3 alphas, hana x 3 conditions
    assert all(r["in_log"] for r in runs), [r["episode_id"] for r in runs if not r["in_log"]]
    assert check(md, runs) == []
    assert all(r["n_lmp_calls"] >= 2 for r in runs)          # decision + planner at least
    assert all(r["chosen_object"] in {"apple", "granola", "pasta", "chocolate"} for r in runs)

    meta = json.loads((out / "meta.json").read_text())
    # the eval started its default robots (two on 2 cores) and ran episodes on each
    from steerposer.eval.experiments import default_robots

    robots = [f"r{k}" for k in range(1, default_robots() + 1)]
    assert meta["robots"] == robots, meta.get("robots")
    assert sorted({r["robot_id"] for r in runs}) == robots
    assert meta["model_id"].startswith("SmolLM2-135M-Instruct")
    assert meta["heldout_violations"] == [] and meta["phrasing_set"] == "heldout-v1"
    steered = next(r for r in runs if r["experiment"] == "users" and r["condition"] == "steered")
    # the planner steered hana with the alpha the calibrator learned from her ratings
    assert steered["alpha_used"] == pytest.approx(meta["user_alphas"]["hana"]["alpha"])
    assert meta["user_alphas"]["hana"]["n_ratings"] == 72
    # what llm_steer computed for this run and what it read: every decision is rows, and
    # hana's 72 rated texts were projected (or read back from the result store)
    work = meta["llm_work"]
    assert sum(work["choice_rows"].values()) >= len({r["episode_id"] for r in runs}), work
    assert work["projections"]["computed"] + work["projections"]["store"] >= 72, work
    assert "| model work | choose rows: " in md
    unsteered = [r for r in runs if r["condition"] in ("unsteered", "prompt_only")]
    assert all(r["alpha_used"] is None for r in unsteered)

    doc = json.loads((out / "table2.json").read_text())
    assert len(doc["alphas"]["hana"]["layers"]) > 0
    assert len(doc["projections"]["hana"]["weight"]) == 72
    assert len(doc["explained_variance"]["healthiness"]) == 30
    for name in ("fig2_success_vs_compliance.png", "fig1_users.png", "fig8_projections.png",
                 "fig7_explained_variance.png"):
        assert (out / "img" / name).stat().st_size > 10_000

    loop = json.loads((out / "loop.json").read_text())
    # one loop user (the three-user loop is tests/calibrator/test_preference_loop.py's
    # and `steerposer eval loop`'s)
    assert [u["favourite"] for u in loop["users"]] == ["chocolate"]
    assert all(len(u["steps"]) == 2 and u["steps"][0]["rating"] in ("like", "dislike")
               for u in loop["users"])
    assert "## The closed preference loop" in md
