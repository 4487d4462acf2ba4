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
    ignored = [base.__class__(**{**base.__dict__, "index": i, "instruction": IGNORED,
                                 "scene_seed": base.scene_seed + i})   # three episodes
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


def test_runs_that_only_differ_by_who_asks_share_one_episode(stack, tmp_path):
    """The users' unsteered requests are one episode per table, whoever asks; their own
    steered ones and differently worded prompt-only ones are not."""
    import json

    from steerposer.eval import experiments

    bus, planner = stack
    tag = new_tag()
    specs = plan.users_plan(runs=2, seed=0, users=("hana", "otto"))
    runner = EvalRunner(bus, tag, episode_timeout=20, progress=False)
    results = runner.run(specs, "users")
    runner.read_back(results)
    assert [r.spec for r in results] == specs
    # 2 users x 3 conditions x 2 runs; otto's 2 unsteered runs are hana's episodes
    assert len(planner.seen) == 10
    by = {(r.spec.user_id, r.spec.condition, r.spec.repeat): r for r in results}
    for repeat in (0, 1):
        hana, otto = by["hana", "unsteered", repeat], by["otto", "unsteered", repeat]
        assert otto.copy_of == hana.spec.index and hana.copy_of is None
        assert otto.episode_id == hana.episode_id and otto.closed == hana.closed
        assert otto.in_log and otto.calls == hana.calls
        for condition in ("steered", "prompt_only"):
            assert by["otto", condition, repeat].copy_of is None
            assert by["otto", condition, repeat].episode_id != by["hana", condition, repeat].episode_id
    rows = [to_row(r, tag, plan.eval_scene(), failures.object_lexicon()) for r in results]
    assert [r["user_id"] for r in rows] == [s.user_id for s in specs]
    assert sum(r["copy_of"] is not None for r in rows) == 2
    # the report says so, and a folder rebuilt from the log keeps the sharing
    from steerposer.eval import report

    folder = tmp_path / "results"
    report.write_runs(rows, folder / "runs.parquet")
    (folder / "meta.json").write_text(json.dumps({"tag": tag, "command": "x"}))
    out, _ = experiments.rebuild(folder, tmp_path / "again", from_log=True)
    assert report.read_runs(out / "runs.parquet") == rows
    assert "2 of the 12 runs are the episode of another user's run" in (
        out / "report.md").read_text()

    # --no-shared-episodes: every run is an episode of its own
    planner.seen.clear()
    alone = EvalRunner(bus, new_tag(), episode_timeout=20, progress=False, share_episodes=False)
    results = alone.run(specs, "users")
    assert len(planner.seen) == 12 and all(r.copy_of is None for r in results)
    assert len({r.episode_id for r in results}) == 12


class RobotPlanner:
    """One robot's stand-in planner: takes the tasks for ``robot_id`` only and runs them one
    at a time, each ``seconds`` long (as the real planner does), on its own thread."""

    def __init__(self, bus, robot_id: str, seconds: float):
        import queue
        import threading

        self.bus, self.robot_id, self.seconds = bus, robot_id, seconds
        self.ran: list[tuple[str, float, float]] = []      # (episode, start, end)
        self.tasks: queue.Queue = queue.Queue()
        threading.Thread(target=self._work, daemon=True).start()
        bus.subscribe([TaskRequested], self.on_task)

    def on_task(self, task: TaskRequested) -> None:
        if task.robot_id == self.robot_id:
            self.tasks.put(task)

    def _work(self) -> None:
        while True:
            task = self.tasks.get()
            start = time.monotonic()
            if task.instruction == IGNORED:
                continue
            time.sleep(self.seconds)
            self.ran.append((task.episode_id, start, time.monotonic()))
            self.bus.publish(EpisodeClosed(
                source="planner", episode_id=task.episode_id, user_id=task.user_id,
                robot_id=task.robot_id, instruction=task.instruction, chosen_object="apple",
                grasped_object="apple", success=True, alpha=dict(task.alpha_override or {}),
                seconds=self.seconds))


@pytest.fixture
def two_robots(bus, service):
    from spine.bus import Bus

    service("event_log", alive="event_log", bus=bus)
    buses = [Bus.open(f"planner-{r}") for r in ("r1", "r2")]
    planners = [RobotPlanner(b, r, 0.4) for b, r in zip(buses, ("r1", "r2"))]
    buses[0].declare_alive("planner")
    yield bus, planners
    for b in buses:
        b.close(flush_timeout=2)


def test_two_robots_run_episodes_side_by_side_and_results_keep_the_specs_order(two_robots):
    bus, planners = two_robots
    tag = new_tag()
    specs = plan.sweep_plan(runs=4, seed=0, alphas=(-1.0, 1.0))       # 8 episodes
    runner = EvalRunner(bus, tag, episode_timeout=20, progress=False, robots=["r1", "r2"])
    started = time.monotonic()
    results = runner.run(specs, "sweep")
    elapsed = time.monotonic() - started
    assert runner.aborted is None
    assert [r.spec.index for r in results] == [s.index for s in specs]
    assert all(r.closed is not None and r.closed.success for r in results)
    # each robot ran its share, one episode at a time, and the two overlapped
    ran = {p.robot_id: p.ran for p in planners}
    assert sorted(len(v) for v in ran.values()) == [4, 4], ran
    by_episode = {eid: robot for robot, v in ran.items() for eid, _, _ in v}
    assert {r.closed.robot_id for r in results} == {"r1", "r2"}
    assert all(by_episode[r.episode_id] == r.closed.robot_id for r in results)
    for v in ran.values():
        assert all(a[2] <= b[1] + 0.05 for a, b in zip(v, v[1:]))       # one at a time
    (s1, e1), (s2, e2) = [(v[0][1], v[-1][2]) for v in ran.values()]
    assert min(e1, e2) - max(s1, s2) > 1.0                                # side by side
    assert elapsed < 8 * 0.4 * 0.75, elapsed                              # not one by one


def test_a_ctrl_c_keeps_the_episodes_that_closed(two_robots, tmp_path):
    """A Ctrl-C (a real SIGINT to a process whose main thread runs the eval's runner, as
    in a terminal) keeps the episodes that closed and sends no new task."""
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    bus, planners = two_robots
    tag = new_tag()
    script = tmp_path / "runs_ten.py"
    script.write_text(
        "import json, signal, sys, time\n"
        # a terminal's Python: SIGINT raises KeyboardInterrupt (a job started in the
        # background by a shell inherits SIGINT ignored, and Python keeps it so)
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "from spine.bus import Bus\n"
        "from steerposer.eval import plan\n"
        "from steerposer.eval.runner import EvalRunner\n"
        "bus = Bus.open('eval')\n"
        "runner = EvalRunner(bus, sys.argv[1], episode_timeout=20, progress=False,\n"
        "                    robots=['r1', 'r2'])\n"
        "print('running', flush=True)\n"
        "started = time.monotonic()\n"
        "results = runner.run(plan.sweep_plan(runs=10, seed=0, alphas=(1.0,)), 'sweep')\n"
        "print(json.dumps({'aborted': runner.aborted, 'seconds': time.monotonic() - started,\n"
        "                  'indices': [r.spec.index for r in results],\n"
        "                  'closed': [r.closed is not None for r in results]}), flush=True)\n"
        "bus.close()\n")
    proc = subprocess.Popen([sys.executable, str(script), tag], env=os.environ.copy(),
                            cwd=Path(__file__).parents[2], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "running", proc.stderr.read()
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)                                   # Ctrl-C after 1 s
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    doc = json.loads(out.strip().splitlines()[-1])
    assert doc["seconds"] < 3.0, doc           # the episodes in flight are not waited for
    n = len(doc["indices"])
    assert doc["aborted"] == f"interrupted (Ctrl-C) after {n} of 10 sweep episodes", doc
    assert 1 <= n < 10 and doc["indices"] == sorted(doc["indices"]) and all(doc["closed"])
    time.sleep(1.0)
    ran = sum(len(p.ran) for p in planners)
    assert ran <= n + 2, (ran, n)              # no new task went out after the Ctrl-C


def test_an_error_on_one_robots_thread_stops_the_run_and_is_raised(two_robots):
    from pydantic import ValidationError

    bus, planners = two_robots
    specs = plan.sweep_plan(runs=6, seed=0, alphas=(1.0,))
    bad = specs[2].__class__(**{**specs[2].__dict__, "instruction": ""})   # not a task
    runner = EvalRunner(bus, new_tag(), episode_timeout=20, progress=False,
                        robots=["r1", "r2"])
    with pytest.raises(ValidationError):
        runner.run(specs[:2] + [bad] + specs[3:], "sweep")
    time.sleep(1.0)
    assert sum(len(p.ran) for p in planners) <= 4     # the rest was not sent


def test_the_loop_serves_other_users_while_a_rating_is_being_learned(two_robots):
    """Three loop users on two robots, and a calibrator that takes 2 s to learn from a
    rating: each user's asks still come one after the other (the next only once their
    rating is in), but the robots serve the other users meanwhile, and a user's counted
    asks go to whichever robot is free."""
    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from schemas.events import RatingSubmitted
    from spine.bus import Bus
    from steerposer.eval.loop import run_loop, to_json

    bus, planners = two_robots
    learn_s = 2.0
    rated: dict[str, tuple[str, float]] = {}        # rating id -> (episode, arrival)
    calibrator = Bus.open("calibrator")
    calibrator.subscribe([RatingSubmitted], lambda r: rated.setdefault(
        r.event_id, (r.episode_id, time.monotonic())))

    def alpha(req: AlphaRequest) -> AlphaReply:
        arrived = rated.get(req.rating_event_id or "")
        return AlphaReply(user_id=req.user_id, alphas=[], rating_applied=bool(
            arrived and time.monotonic() - arrived[1] >= learn_s))

    calibrator.serve(KEY_ALPHA, AlphaRequest, alpha, workers=4)
    try:
        time.sleep(0.3)
        started = time.monotonic()
        users, stopped = run_loop(bus, new_tag(), favourites=("apple", "granola", "chocolate"),
                                  train=2, test=4, episode_timeout=20, progress=False,
                                  robots=["r1", "r2"])
        elapsed = time.monotonic() - started
    finally:
        calibrator.close(flush_timeout=2)
    assert stopped is None
    doc = to_json(users, 2, 4)
    assert [len(u["steps"]) for u in doc["users"]] == [6, 6, 6]
    assert all([s["phase"] for s in u["steps"]] == ["train"] * 2 + ["test"] * 4
               for u in doc["users"])
    assert [u["test_hits"] for u in doc["users"]] == [4, 0, 0]   # the stand-ins bring apples
    assert all(s["rate_to_alpha_s"] >= learn_s for u in doc["users"] for s in u["steps"][:2])
    ran = {eid: (p.robot_id, start, end) for p in planners for eid, start, end in p.ran}
    assert len(ran) == 18
    learned_at = {eid: t + learn_s for eid, t in rated.values()}
    spans = []
    for u in doc["users"]:
        eids = [s["episode_id"] for s in u["steps"]]
        # one ask after the other, each only once the rating before it was learned
        assert ran[eids[1]][1] >= learned_at[eids[0]] - 0.05
        assert all(ran[e][1] >= learned_at[eids[1]] - 0.05 for e in eids[2:])
        spans.append((ran[eids[0]][1], ran[eids[1]][2]))
    # the three users' rated asks overlap in time: nobody waited for another's chain
    assert max(s for s, _ in spans) < min(e for _, e in spans), spans
    robots_of_tests = {ran[s["episode_id"]][0] for u in doc["users"] for s in u["steps"][2:]}
    assert robots_of_tests == {"r1", "r2"}
    # one chain after another would take 2 x 2 x (0.4 + 2) s on one robot alone
    assert elapsed < 9.0, elapsed
