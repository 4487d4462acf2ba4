"""The report from synthetic runs: its numbers agree with runs.parquet, its figures are
written, it can be rebuilt from the folder alone and published into docs/."""
import json
import random

import numpy as np
import pytest

from schemas.events import AlphaUpdated, LayerAlpha
from steerposer.commands import eval as eval_cmd
from steerposer.eval import experiments, plan, report, table2
from steerposer.eval.runner import new_tag
from tests.eval.report_check import check, read_rows, table_after
from tests.eval.synthetic import result, rows

OBJECTS = ["apple", "granola", "pasta", "chocolate"]


def synthetic_results(tag):
    rng = random.Random(7)
    specs = plan.sweep_plan(runs=3, seed=0) + plan.users_plan(runs=2, seed=0,
                                                              start_index=7 * 3)
    out = []
    for s in specs:
        roll = rng.random()
        chosen = rng.choice(OBJECTS)
        if s.index == 5:
            out.append(result(s, tag, chosen=None, grasped=None, success=False, closed=False))
        elif roll < 0.6:
            out.append(result(s, tag, chosen=chosen, grasped=chosen, success=True))
        elif roll < 0.75:
            out.append(result(s, tag, chosen=chosen, grasped=None, success=False,
                              failure_mode="no_grasp", error="the code ran but nothing was grasped"))
        elif roll < 0.85:
            out.append(result(s, tag, chosen=chosen, grasped=None, success=False,
                              failure_mode="invalid_code",
                              composer=f"x = detect('{chosen} or pasta')\n",
                              error="error: lmp:composer line 1: not in the scene",
                              repairs=["cut 'or' in 'a or b'"]))
        else:
            out.append(result(s, tag, chosen=chosen, grasped=None, success=False,
                              failure_mode="sandbox_limit", error="timeout: wall clock"))
    return out


def table2_doc():
    rng = np.random.default_rng(0)
    layers = list(range(12, 24))
    alphas, projections = {}, {}
    for user, sign in (("hana", 1), ("milo", 0.3), ("otto", -1)):
        la = [LayerAlpha(layer=layer, pos=1 + sign, neg=1 - sign, score=sign / 2, strength=sign)
              for layer in layers]
        alphas[user] = AlphaUpdated(source="calibrator", user_id=user, concept="healthiness",
                                    alpha=sign, layers=la, n_ratings=72, vector_id="v1")
        weight = np.array([1.0] * 36 + [-1.0] * 36)
        first = rng.normal(size=(72, len(layers))) + sign * weight[:, None]
        second = rng.normal(size=(72, len(layers)))
        projections[user] = table2.UserProjections(user, layers, first, second, weight)
    data = table2.Table2Data(concept="healthiness", model_id="m@1", vector_id="v1",
                             explained_variance={"healthiness": list(np.linspace(0.1, 0.4, 30))},
                             steering_layers=layers, alphas=alphas, projections=projections)
    return json.loads(json.dumps(table2.to_json(data)))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    tag = new_tag()
    results = synthetic_results(tag)
    runs = rows(results, tag)
    paths = report.paths_doc(results)
    (out / "trajectories.json").write_text(json.dumps(paths))
    report.write_runs(runs, out / "runs.parquet")
    meta = {"tag": tag, "command": "steerposer eval all --runs 3 --seed 0", "seed": 0, "runs": 3,
            "phrasing_set": "heldout-v1", "phrasings": ["a", "b", "c"], "scene_seeds": [1, 2, 3],
            "seed_range": [1_000_000, 2_000_000], "model_id": "m@1", "vector_id": "v1",
            "steering_layers": list(range(12, 24)), "wall_seconds": 60,
            "user_alphas": {"hana": {"alpha": 1.0, "n_ratings": 72, "relevant": True}},
            "llm_work": {"choice_rows": {"memory": 30, "store": 1200, "computed": 4},
                         "projections": {"memory": 0, "store": 72, "computed": 0},
                         "result_store": "/models/stats/m-1"}}
    (out / "meta.json").write_text(json.dumps(meta))
    doc = table2_doc()
    (out / "table2.json").write_text(json.dumps(doc))
    report.build(out, runs, meta, doc, paths=paths)
    return out


def test_report_numbers_agree_with_runs_parquet(folder):
    md = (folder / "report.md").read_text()
    runs = read_rows(folder / "runs.parquet")
    assert len(runs) == 7 * 3 + 3 * 3 * 2
    assert check(md, runs) == []


def test_the_report_says_what_the_model_computed_and_what_it_read(folder):
    md = (folder / "report.md").read_text()
    assert ("| model work | choose rows: 4 computed, 1,200 from the result store, 30 from "
            "memory; projections: 0 computed, 72 from the result store |") in md


def test_the_check_catches_a_report_that_disagrees(folder):
    md = (folder / "report.md").read_text()
    runs = read_rows(folder / "runs.parquet")
    flipped = [dict(r) for r in runs]
    first = next(r for r in flipped if r["experiment"] == "sweep")
    first["success"] = not first["success"]
    assert check(md, flipped) != []


def test_every_failed_run_has_exactly_one_class(folder):
    runs = read_rows(folder / "runs.parquet")
    for r in runs:
        assert (r["failure_class"] is not None) == r["failed"], r
    timeout = [r for r in runs if r["failure_class"] == "timeout"]
    assert len(timeout) == 1 and timeout[0]["reason"] == "timeout"


def test_figures_are_pngs(folder):
    for name in report.FIGURES.values():
        data = (folder / "img" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name


def test_report_states_model_seeds_command_and_the_heldout_set(folder):
    md = (folder / "report.md").read_text()
    for needle in ("`m@1`", "steerposer eval all --runs 3 --seed 0", "heldout-v1",
                   "Scene seeds (run r uses seed r): 1, 2, 3", "VoxPoser (peer, published)",
                   "Table II", "Fig. 7", "Fig. 8", "AUC on PC1", "PC2 separation"):
        assert needle in md, needle


def test_table2_section_shows_each_users_layers_and_separation(folder):
    md = (folder / "report.md").read_text()
    table = table_after(md, "## 4. What the calibrator learned", ("layer",))
    assert [t["layer"] for t in table][:2] == ["12", "13"] and table[-1]["layer"] == "avg"
    assert table[0]["hana α_l"] == "+1.00" and table[0]["otto α_l"] == "-1.00"
    sep = table_after(md, "### Fig. 8", ("user", "layer"))
    hana = next(t for t in sep if t["user"] == "hana" and t["layer"] == "mean, all layers")
    otto = next(t for t in sep if t["user"] == "otto" and t["layer"] == "mean, all layers")
    # liked interactions of the healthy user project higher on PC1, the junk-food user's lower
    assert float(hana["AUC on PC1"]) > 0.7 and float(otto["AUC on PC1"]) < 0.3
    assert 0.5 <= float(hana["PC2 separation"]) < 0.7      # PC2 is noise in this data


def test_cli_rebuilds_the_report_from_the_folder_alone(folder, tmp_path, capsys):
    from steerposer.cli import main

    out = tmp_path / "again"
    assert main(["eval", "report", "--from", str(folder), "--out", str(out), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["report"] == str(out / "report.md")
    assert printed["summary"]["sweep"]["+2"]["n"] == 3
    def strip(text):
        return text  # the report is a pure function of the folder
    assert strip((out / "report.md").read_text()) == strip((folder / "report.md").read_text())


def test_publishing_keeps_the_hand_written_reading(folder, tmp_path):
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "results.md").write_text("# Results\n\nOur reading.\n\n"
                                     f"{eval_cmd.READING_END}\n\nold report\n")
    eval_cmd.publish_to_docs(folder, docs)
    text = (docs / "results.md").read_text()
    assert text.startswith("# Results\n\nOur reading.")
    assert "old report" not in text and "## SteerPoser evaluation" in text
    assert "![success vs compliance](img/results/fig2_success_vs_compliance.png)" in text
    assert (docs / "img" / "results" / "fig2_success_vs_compliance.png").is_file()
    runs = read_rows(folder / "runs.parquet")
    published = text.replace("### 1. Success", "## 1. Success").replace("#### sweep", "### sweep") \
        .replace("### 3. Users", "## 3. Users")
    assert check(published, runs) == []


@pytest.mark.parametrize("argv,message", [
    (["eval", "sweep", "--runs", "0"], "--runs"),
    (["eval", "sweep", "--alphas=3"], "alphas must be in [-2, 2]"),
    (["eval", "users", "--users", "sammy"], "reference users are"),
    (["eval", "sweep", "--phrasings", "99"], "held-out phrasings"),
    (["eval", "report"], "needs --from"),
    (["eval", "sweep", "--from", "x"], "--from is for"),
    (["eval", "loop", "--scene", "safety", "--loop-favourites", "apple"],
     "loop favourites of scene 'safety' are letter_opener, scissors, kitchen_knife"),
    (["eval", "users", "--scene", "eco", "--users", "hana"], "not a reference user of scene"),
    (["eval", "sweep", "--scene", "kitchen"], "invalid choice"),
])
def test_bad_arguments_exit_2_with_a_message(argv, message, capsys):
    from steerposer.cli import main

    with pytest.raises(SystemExit) as e:
        code = main(argv)
        raise SystemExit(code)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_a_scene_evaluation_defaults_to_that_scenes_users_and_loop_favourites(monkeypatch):
    from steerposer.cli import main
    from steerposer.eval import experiments

    seen = {}

    def run(config):        # stands in for the run itself: what the CLI configured
        seen["config"] = config
        raise SystemExit(0)
    monkeypatch.setattr(experiments, "run", run)
    with pytest.raises(SystemExit):
        main(["eval", "all", "--scene", "safety", "--quick"])
    config = seen["config"]
    assert config.scene == "safety" and config.users == ("sol", "ivy", "rex")
    assert config.loop_favourites == ("letter_opener", "scissors", "kitchen_knife")
    assert "--scene safety" in config.command()


def test_rebuild_refuses_a_folder_that_is_not_a_results_folder(tmp_path):
    from steerposer.cli_errors import CliError

    with pytest.raises(CliError, match="not a results folder"):
        experiments.rebuild(tmp_path)


def test_episodes_round_trip_and_rebuild_reclassifies_from_them(tmp_path):
    from steerposer.eval.runner import read_episodes, write_episodes

    tag = new_tag()
    results = synthetic_results(tag)
    write_episodes(results, tmp_path / "episodes.jsonl")
    again = read_episodes(tmp_path / "episodes.jsonl")
    assert rows(again, tag) == rows(results, tag)
    # a stale runs.parquet (say, classified by older code) is re-derived from the episodes
    stale = rows(results, tag)
    for r in stale:
        r["failure_class"] = "invalid_code" if r["failed"] else None
    report.write_runs(stale, tmp_path / "runs.parquet")
    (tmp_path / "meta.json").write_text(json.dumps({"tag": tag, "command": "x"}))
    experiments.rebuild(tmp_path)
    assert read_rows(tmp_path / "runs.parquet") == rows(results, tag)


def test_first_listed_counts_the_decisions_options_not_the_object_put_away():
    # a put-into episode lists the bottle too (first, here): the decision chose among the
    # bins, so the first-listed option is the first bin listed
    from steerposer.eval import failures
    from steerposer.eval.runner import to_row
    from tests.eval.synthetic import result

    eco = plan.eval_scene("eco")
    spec = plan.sweep_plan(runs=1, seed=0, alphas=(1.0,), scene="eco")[0]
    r = result(spec, new_tag(), chosen="trash_bin", grasped="bottle", success=True)
    assert r.closed is not None
    r.closed = r.closed.model_copy(update={
        "task_kind": "put_into", "placed_in": "trash_bin",
        "objects": ["bottle", "trash_bin", "recycling_bin", "compost_bin"]})
    row = to_row(r, "t", eco, failures.object_lexicon())
    assert row["object_order"] == "bottle,trash_bin,recycling_bin,compost_bin"
    assert row["first_listed"] == "trash_bin" and row["chose_first_listed"] is True
    assert row["delivered"] == "trash_bin"


def test_the_loop_section_says_who_was_told_their_favourite_is_out_of_reach():
    from steerposer.eval.loop import LoopStep, LoopUser, section, to_json

    def user(favourite, picks, told):
        u = LoopUser(f"loop-{favourite}", favourite, scene="eco")
        for k, chosen in enumerate(picks):
            u.steps.append(LoopStep("train", f"e{k}", "p", 1, chosen, True, 0.0,
                                    rating="like" if chosen == favourite else "dislike",
                                    alpha_after=0.25, all_disliked=told if k else []))
        u.steps.append(LoopStep("test", "t", "p", 1, picks[-1], True, 0.25))
        return u

    doc = to_json([user("compost_bin", ["recycling_bin", "trash_bin"],
                        ["recycling_bin", "trash_bin"]),
                   user("trash_bin", ["recycling_bin", "trash_bin"], [])], train=2, test=1)
    text = section(doc)
    assert ("the compost_bin-lover (composts everything) disliked every object the robot "
            "picks at any alpha (recycling_bin, trash_bin)") in text
    assert "trash_bin-lover" not in text.split("Told by")[1]
