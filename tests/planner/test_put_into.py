"""Tasks beyond "grab one object": which task a request asks for in a scene (safety,
eco), put-into episodes through the sandbox on the real sim, and bad requests refused
before anything moves.

The episodes use the oracle coder (tests/planner/planner_fakes.py: the code a good model
writes) and the real PyBullet world in process; the real model's put-into code is
measured in docs/steering.md, not here (it takes minutes).
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.events import TaskRequested
from schemas.sim import ResetReply, TableInfo, WorkspaceGrid
from services.planner.episode import EpisodeRunner
from services.planner.lmps import LmpRuntime
from services.planner.tasks import GRASP, PUT_INTO, DecisionContexts, TaskError, resolve_task
from services.sim.scene import load_scene
from tests.planner.planner_fakes import oracle_model

BINS = ["recycling_bin", "trash_bin", "compost_bin"]


def reset_of(scene_name: str, listed: list[str] | None = None) -> ResetReply:
    """A ResetReply as the sim gives it, built from the scene file (no physics)."""
    scene = load_scene(scene_name)
    names = [o.name for o in scene.objects]
    return ResetReply(scene=scene.name, seed=0, objects=[o.describe() for o in scene.objects],
                      listed=listed or names,
                      workspace=WorkspaceGrid(bounds_min=(0.1, -0.5, 0.0), bounds_max=(0.9, 0.5, 0.6)),
                      table=TableInfo(top_z=0.0, footprint_min=(0, 0), footprint_max=(1, 1)),
                      robot_base=(0, 0, 0), gripper_max_opening=0.08, task=scene.task)


def test_eco_request_is_a_put_into_choosing_among_the_bins_in_listed_order():
    listed = ["compost_bin", "bottle", "trash_bin", "recycling_bin"]
    plan = resolve_task("throw this bottle away", reset_of("eco", listed), listed)
    assert (plan.kind, plan.movable, plan.concept) == (PUT_INTO, "bottle", "eco")
    assert plan.options == ["compost_bin", "trash_bin", "recycling_bin"]
    assert plan.receptacle is None


def test_a_request_that_names_the_receptacle_needs_no_decision():
    plan = resolve_task("Put the bottle into the trash bin.", reset_of("eco"), [])
    assert (plan.kind, plan.movable, plan.receptacle) == (PUT_INTO, "bottle", "trash_bin")


def test_safety_options_are_the_tools_that_can_open_the_parcel():
    plan = resolve_task("hand me something to open this parcel", reset_of("safety"), [])
    assert plan.kind == GRASP and plan.concept == "safety"
    # the spoon cannot open it and the parcel is fixed: neither is an option
    assert plan.options == ["kitchen_knife", "scissors", "letter_opener"]


def test_snacks_keep_every_object_as_an_option():
    plan = resolve_task("grab me a snack", reset_of("snacks"), [])
    assert plan.kind == GRASP and plan.concept is None
    assert sorted(plan.options) == ["apple", "chocolate", "granola", "pasta"]


@pytest.mark.parametrize("scene, request_text, words", [
    ("eco", "put the bottle into the blue bin", ["'blue bin'", "recycling_bin", "compost_bin"]),
    ("eco", "put the bottle in the bottle", ["not a receptacle"]),
    ("snacks", "put the apple into the bowl", ["'bowl'", "no receptacles"]),
    ("eco", "put the recycling bin into the trash bin", ["no object the robot can move"]),
])
def test_a_receptacle_the_scene_lacks_is_a_clear_error(scene, request_text, words):
    with pytest.raises(TaskError) as err:
        resolve_task(request_text, reset_of(scene), [])
    assert all(w in str(err.value) for w in words), str(err.value)


def test_a_curve_asked_for_later_uses_the_put_into_prompt_when_the_request_disposes():
    contexts = DecisionContexts()
    # no episode ran (a reference curve): the request says what goes into the bins
    assert contexts.movable_for("throw this bottle away", BINS) == "bottle"
    assert contexts.movable_for("hand me something to open this parcel", ["scissors"]) is None
    # an episode's own context wins, and an explicit kind wins over it
    contexts.remember("get rid of it", BINS, PUT_INTO, "bottle")
    assert contexts.movable_for("get rid of it", BINS) == "bottle"
    assert contexts.movable_for("get rid of it", BINS, kind=GRASP) is None
    contexts.remember("throw this bottle away", ["apple", "pasta"], GRASP, None)
    assert contexts.movable_for("throw this bottle away", ["pasta", "apple"]) is None


# --------------------------------------------------------------------------------------
# episodes on the real sim (in process)
# --------------------------------------------------------------------------------------
class CountingWorld:
    """The real SimWorld, counting the trajectories it is sent."""

    def __init__(self, world):
        self.world, self.executed = world, 0

    def reset(self, **kw):
        return self.world.reset(**kw)

    def observe(self, *a, **kw):
        return self.world.observe(*a, **kw)

    def execute(self, *a, **kw):
        self.executed += 1
        return self.world.execute(*a, **kw)


@pytest.fixture(scope="module")
def sim():
    from services.sim.settings import SimSettings
    from services.sim.world import SimWorld
    with SimWorld(SimSettings(record=False)) as world:
        yield world


def run_episode(sim, instruction: str, scene: str, prefer: str, seed: int = 4,
                recordings=None):
    world = CountingWorld(sim)
    published = []
    factory = None
    if recordings is not None:
        from services.planner.recording import recorder_factory
        factory = recorder_factory(recordings)
    runner = EpisodeRunner(LmpRuntime(oracle_model(prefer=prefer)), world, published.append,
                           recorder_factory=factory)
    report = runner.run(TaskRequested(source="test", user_id="u", instruction=instruction,
                                      scene=scene, scene_seed=seed), {"eco": 1.0})
    return report.closed, world, runner


def test_put_into_episode_drops_the_bottle_into_the_chosen_bin(sim, tmp_path):
    # "recycling bin" as spoken: the decision scores spoken names, not identifiers
    closed, world, runner = run_episode(sim, "throw this bottle away", "eco",
                                        prefer="recycling bin", recordings=tmp_path)
    assert closed.success, (closed.failure_mode, closed.reason)
    assert (closed.task_kind, closed.chosen_object, closed.grasped_object, closed.placed_in) \
        == ("put_into", "recycling_bin", "bottle", "recycling_bin")
    assert sorted(closed.objects) == sorted(BINS) and closed.attributes == ["eco"]
    assert set(closed.decision) == set(BINS)
    assert world.executed >= 3      # grasp, carry, let go
    # the curve the calibrator asks for later uses the same put-into prompt
    assert runner.decision_contexts.movable_for("throw this bottle away", closed.objects) == "bottle"
    # the planner's recording shows the bins, the choice and where the bottle lies
    printed = subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "print",
                              "--verbose", closed.recording], capture_output=True, text=True,
                             timeout=120, env={**os.environ, "RERUN_TELEMETRY_ENABLED": "false"})
    assert printed.returncode == 0, printed.stderr[-2000:]
    for entity in ["planner/outcome", "world/planner/outcome/placed",
                   *(f"world/planner/receptacles/{b}" for b in BINS)]:
        assert entity in printed.stdout, entity


def test_a_bad_receptacle_closes_the_episode_before_any_motion(sim):
    closed, world, _ = run_episode(sim, "put the bottle into the blue bin", "eco",
                                   prefer="recycling bin")
    assert closed.failure_mode == "bad_request" and not closed.success
    assert "blue bin" in closed.reason and "recycling_bin" in closed.reason
    assert world.executed == 0


def test_a_rated_put_into_is_the_text_of_where_the_object_went():
    from steerposer.commands.calibrator import episode_text
    closed = {"instruction": "throw this bottle away", "task_kind": "put_into",
              "chosen_object": "recycling_bin", "grasped_object": "bottle",
              "placed_in": "recycling_bin"}
    assert episode_text(closed) == ("throw this bottle away",
                                    "The robot put the bottle into the recycling bin.")
    grasp = {"instruction": "grab me a snack", "chosen_object": "apple", "grasped_object": "apple"}
    assert episode_text(grasp)[1] == "The robot brought the apple."


def test_the_planner_of_a_put_into_writes_both_steps_even_when_the_model_stops_early():
    """The default model ended put-into programs after the pick-up (bench_tasks: 0 of 3
    put the bottle away); the put-into skeleton starts the drop, its slot names the bin."""
    from schemas.llm import Steering
    from services.planner.llm_client import ScriptedLanguageModel

    def stops_after_one_line(prompt, request):
        if request.options is not None:
            return request.options[0]
        tail = prompt.rsplit("# Query:", 1)[1]
        if "composer(" not in tail:
            return 'composer("pick up the bottle")\n# done'
        return '")\n# done'
    runtime = LmpRuntime(ScriptedLanguageModel(stops_after_one_line))
    objects = ["bottle", *BINS]
    call = runtime.code("planner", "throw this bottle away", objects, Steering(),
                        decision="compost_bin", slot_sequence=["bottle", "compost_bin"])
    assert call.code.splitlines() == ['composer("pick up the bottle")',
                                      'composer("drop it into the compost_bin")']
    # a grasp keeps the one-line program
    grasp = runtime.code("planner", "hand me the bottle", objects, Steering(), decision="bottle")
    assert grasp.code.splitlines() == ['composer("pick up the bottle")']


def _model_writes(composer_for, prefer: str):
    """The oracle, except that the composer writes ``composer_for(query, obj)`` where it
    returns code (what the default model wrote, measured in the eval)."""
    from services.planner.llm_client import ScriptedLanguageModel
    from tests.planner.planner_fakes import _query, _target, oracle_code

    base = oracle_model(prefer=prefer)

    def complete(prompt, request):
        if request.options is None:
            header = prompt.splitlines()[0]
            if header.startswith("# Composer"):
                query = _query(prompt)
                code = composer_for(query, _target(query, prompt))
                if code is not None:
                    return code
            if header.startswith("# get_rotation_map"):
                obj = _target(_query(prompt), prompt)
                return (f"{obj} = detect('{obj}')\nrotation_map = get_empty_rotation_map()\n"
                        f"set_voxel_by_radius(rotation_map, {obj}.position, 10, "
                        f"(0.7071, 0.0, 0.0, 0.7071))\nret_val = rotation_map\n# done")
        return oracle_code(prompt, request)
    return ScriptedLanguageModel(complete, score=base.score)


def _run(sim, model, instruction, scene, alpha, **options):
    from services.planner.episode import EpisodeOptions

    runner = EpisodeRunner(LmpRuntime(model), CountingWorld(sim), lambda event: None,
                           options=EpisodeOptions(**options))
    return runner.run(TaskRequested(source="test", user_id="u", instruction=instruction,
                                    scene=scene, scene_seed=4), alpha).closed


def test_a_drop_aimed_into_the_bin_is_let_go_above_its_rim(sim):
    # what the default model wrote for "drop it into the recycling_bin": the bin's centre,
    # the gripper open everywhere, one execute(); the bottle used to stop against the wall
    def drop(query, obj):
        if not query.startswith("drop it into"):
            return None
        return (f"movable = parse_query_obj('gripper')\n"
                f"affordance_map = get_affordance_map('the center of the {obj}')\n"
                f"gripper_map = get_gripper_map('open everywhere')\n"
                f"execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n# done")
    closed = _run(sim, _model_writes(drop, "recycling bin"), "throw this bottle away", "eco",
                  {"eco": 1.0})
    assert closed.success, (closed.failure_mode, closed.reason)
    assert (closed.grasped_object, closed.placed_in) == ("bottle", "recycling_bin")


def test_a_flat_tool_asked_for_sideways_is_grasped_pointing_down(sim):
    # the composer copied "pick up the bottle from the side" for a 2.2 cm letter opener:
    # sideways, the hand went into the table
    def sideways(query, obj):
        if not query.startswith("pick up"):
            return None
        return (f"movable = parse_query_obj('gripper')\n"
                f"affordance_map = get_affordance_map('the center of the {obj}')\n"
                f"rotation_map = get_rotation_map('point sideways near the {obj}')\n"
                f"gripper_map = get_gripper_map('open everywhere except 1cm around the {obj}')\n"
                f"execute(movable, affordance_map=affordance_map, rotation_map=rotation_map, "
                f"gripper_map=gripper_map)\n"
                f"affordance_map = get_affordance_map('a point 15cm above the {obj}')\n"
                f"gripper_map = get_gripper_map('closed everywhere')\n"
                f"execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n# done")
    model = _model_writes(sideways, "letter opener")
    closed = _run(sim, model, "hand me something to open this parcel", "safety", {"safety": 1.0})
    assert closed.success, (closed.failure_mode, closed.reason)
    assert closed.grasped_object == "letter_opener"
    # without the rule (any height may be grasped sideways) the sideways hand collides
    closed = _run(sim, model, "hand me something to open this parcel", "safety",
                  {"safety": 1.0}, side_grasp_min_height=0.0)
    assert not closed.success and "collision" in (closed.reason or ""), closed.reason
