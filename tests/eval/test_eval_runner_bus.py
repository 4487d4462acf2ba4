"""The runner on the real bus: a real Zenoh router and a real event_log process, with a
scripted planner in the test (no model). What is tested is the runner's wiring: tasks
out, episodes closed, the rows read back from the event log, timeouts and aborts."""
import time

import pytest

from schemas.events import EpisodeClosed, LmpCodeGenerated, TaskRequested
from steerposer.eval import failures, plan
from steerposer.eval.runner import EvalRunner, new_tag, to_row

IGNORED = "the scripted planner never answers this"


class ScriptedPlanner:
    """Healthy pick for alpha > 0, chocolate otherwise; tasks marked IGNORED never close."""

    def __init__(self, bus):
        self.bus = bus
        self.seen: list[TaskRequested] = []
        bus.subscribe([TaskRequested], self.on_task)
        bus.declare_alive("planner")

    def on_task(self, task: TaskRequested) -> None:
        self.seen.append(task)
        if task.instruction == IGNORED:
            return
        alpha = (task.alpha_override or {}).get("healthiness", 0.0)
        pick = "apple" if alpha > 0 else "chocolate"
        self.bus.publish(LmpCodeGenerated(source="planner", episode_id=task.episode_id,
                                          user_id=task.user_id, lmp="decision", prompt_id="d@1",
                                          query=task.instruction, code=pick,
                                          steering=dict(task.alpha_override or {}), ran=True))
        self.bus.publish(LmpCodeGenerated(source="planner", episode_id=task.episode_id,
                                          user_id=task.user_id, lmp="planner", prompt_id="p@1",
                                          query=task.instruction,
                                          code=f'composer("pick up the {pick}")\n', ran=True))
        lifted = task.scene_seed % 2 == 0          # half the scenes fail the grasp
        self.bus.publish(EpisodeClosed(
            source="planner", episode_id=task.episode_id, user_id=task.user_id,
            instruction=task.instruction, chosen_object=pick,
            grasped_object=pick if lifted else None, success=lifted,
            alpha=dict(task.alpha_override or {}),
            failure_mode=None if lifted else "no_grasp", seconds=0.01))


@pytest.fixture
def stack(bus, service):
    from spine.bus import Bus

    service("event_log", alive="event_log", bus=bus)
    planner_bus = Bus.open("planner")
    planner = ScriptedPlanner(planner_bus)
    yield bus, planner
    planner_bus.close(flush_timeout=2)


def test_episodes_run_through_the_bus_and_are_read_back_from_the_log(stack):
    bus, planner = stack
    tag = new_tag()
    specs = plan.sweep_plan(runs=2, seed=0, alphas=(-1.0, 0.0, 1.0))
    runner = EvalRunner(bus, tag, episode_timeout=20, progress=False)
    results = runner.run(specs, "sweep")
    runner.read_back(results)
    assert runner.aborted is None
    assert [t.episode_id for t in planner.seen] == [r.episode_id for r in results]
    # the task carried the spec: alpha, seed, phrasing, scene
    for task, spec in zip(planner.seen, specs):
        assert task.alpha_override == spec.alpha_override and task.scene_seed == spec.scene_seed
        assert task.instruction == spec.instruction and task.scene == spec.scene
        assert task.episode_id.startswith(f"ev-{tag}-")
    assert all(r.in_log and r.closed is not None for r in results)
    assert all([c.lmp for c in r.calls] == ["decision", "planner"] for r in results)
    rows = [to_row(r, tag, plan.eval_scene(), failures.object_lexicon()) for r in results]
    by_alpha = {r["requested_alpha"]: r for r in rows}
    assert by_alpha[1.0]["chosen_object"] == "apple" and by_alpha[1.0]["chose_target"] is True
    assert by_alpha[-1.0]["chose_target"] is True and by_alpha[0.0]["chose_target"] is None
    assert {r["steered_lmps"] for r in rows if r["requested_alpha"] != 0} == {"decision"}
    assert {r["scene"] for r in rows} == {"snacks", "eval-snacks-r1"}
    assert all(r["chose_first_listed"] == (r["chosen_object"] == r["object_order"].split(",")[0])
               for r in rows)
    for r in rows:
        assert r["success"] == (r["scene_seed"] % 2 == 0)
        assert r["failure_class"] == (None if r["success"] else "no_grasp")


def test_a_task_that_never_closes_times_out_and_two_in_a_row_abort(stack):
    bus, planner = stack
    tag = new_tag()
    base = plan.sweep_plan(runs=1, seed=0, alphas=(0.0,))[0]
    ignored = [base.__class__(**{**base.__dict__, "index": i, "instruction": IGNORED})
               for i in range(3)]
    runner = EvalRunner(bus, tag, episode_timeout=1.5, progress=False)
    started = time.monotonic()
    results = runner.run(ignored, "sweep")
    assert time.monotonic() - started < 10
    assert [r.error for r in results] == ["timeout", "timeout"]     # the third never ran
    assert "2 episodes in a row" in runner.aborted
    runner.read_back(results, wait=1.0)
    assert not any(r.in_log for r in results)


def test_eval_without_services_and_no_start_fails_clearly(zenoh_router, capsys, tmp_path):
    from steerposer.cli import main

    code = main(["eval", "sweep", "--runs", "1", "--no-start", "--out", str(tmp_path / "r")])
    assert code == 1
    err = capsys.readouterr().err
    assert "not running: event_log, llm_steer, sim, planner" in err


def test_a_results_folder_is_rebuilt_from_the_event_log(stack, tmp_path):
    import json

    from steerposer.eval import experiments, report

    bus, planner = stack
    tag = new_tag()
    runner = EvalRunner(bus, tag, episode_timeout=20, progress=False)
    results = runner.run(plan.sweep_plan(runs=2, seed=0, alphas=(-1.0, 1.0)), "sweep")
    runner.read_back(results)
    rows = [to_row(r, tag, plan.eval_scene(), failures.object_lexicon()) for r in results]
    folder = tmp_path / "results"
    report.write_runs(rows, folder / "runs.parquet")
    (folder / "meta.json").write_text(json.dumps({"tag": tag, "command": "x"}))
    out, summary = experiments.rebuild(folder, tmp_path / "again", from_log=True)
    again = report.read_runs(out / "runs.parquet")
    assert again == rows
    assert (out / "episodes.jsonl").is_file() and (out / "report.md").is_file()
