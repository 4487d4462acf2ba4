"""The safety and eco scenes: scene tasks, receptacles (open boxes fixed to the table), a
scripted grasp-and-place, where a let-go object comes to rest, and bad scene files."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.events import EpisodeClosed, OutcomeRecorded, Waypoint, parse_event
from schemas.grasping import place_into, top_down_grasp
from schemas.sim import task_options
from services.sim.recording import Recordings, recording_path
from services.sim.scene import GRIPPER_MAX_OPENING, SceneError, load_scene, sample_placements
from services.sim.settings import SimSettings

BINS = ("recycling_bin", "trash_bin", "compost_bin")
SCENES = Path(__file__).resolve().parents[2] / "services" / "sim" / "scenes"


def test_safety_and_eco_scenes_declare_their_task_and_every_option_carries_the_concept():
    for name, concept in (("safety", "safety"), ("eco", "eco")):
        scene = load_scene(name)
        assert scene.task is not None and scene.task.concept == concept
        options = task_options(scene.task, [o.describe() for o in scene.objects])
        assert len(options) >= 3
        for option in options:
            assert 0.0 <= scene.object(option).attributes[concept] <= 1.0
        for obj in scene.objects:
            if not obj.is_fixed:   # graspable top-down
                assert min(obj.size[0], obj.size[1]) < GRIPPER_MAX_OPENING - 0.01
    safety = load_scene("safety")
    tools = {o.name: o.attributes for o in safety.objects if "safety" in o.attributes}
    assert set(tools) == {"kitchen_knife", "scissors", "letter_opener", "plastic_spoon"}
    # the safest tool cannot do the job; the safest of those that can is the letter opener
    assert max(tools, key=lambda t: tools[t]["safety"]) == "plastic_spoon"
    able = [t for t in tools if tools[t]["can_open"]]
    assert max(able, key=lambda t: tools[t]["safety"]) == "letter_opener"
    eco = load_scene("eco")
    assert [o.name for o in eco.objects if o.receptacle] == list(BINS)
    assert max(BINS, key=lambda b: eco.object(b).attributes["eco"]) == "recycling_bin"


@pytest.mark.parametrize("name", ["safety", "eco"])
def test_placements_around_pinned_objects_never_overlap(name):
    scene = load_scene(name)
    for seed in range(300):
        placed = sample_placements(scene, seed)
        for i, (a, pa) in enumerate(zip(scene.objects, placed)):
            if a.at is not None:
                assert (pa.x, pa.y, pa.yaw) == a.at
            for b, pb_ in list(zip(scene.objects, placed))[i + 1:]:
                if a.at is not None and b.at is not None:
                    continue   # pinned side by side as the scene file says
                gap = math.hypot(pa.x - pb_.x, pa.y - pb_.y) - a.footprint_radius - b.footprint_radius
                assert gap >= scene.placement.min_gap - 1e-9, (seed, a.name, b.name)


def _variant(tmp_path, name: str, edit) -> Path:
    data = json.loads((SCENES / f"{name}.json").read_text())
    edit(data)
    path = tmp_path / f"{name}_bad.json"
    path.write_text(json.dumps(data))
    return path


def _set(path: list, value):
    def edit(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        if value is KeyError:
            del node[path[-1]]
        else:
            node[path[-1]] = value
    return edit


@pytest.mark.parametrize("name, edit, words", [
    ("eco", _set(["shelf"], True), ["shelf", "Extra inputs are not permitted"]),
    ("eco", _set(["objects", 1, "lid"], "open"), ["objects.1.lid", "Extra inputs"]),
    ("eco", _set(["task", "recycle"], True), ["task.recycle", "Extra inputs"]),
    ("safety", _set(["objects", 1, "attributes", "safety"], KeyError),
     ["'scissors' has no 'safety' attribute"]),
    ("eco", _set(["objects", 2, "attributes", "eco"], 1.5), ["trash_bin", "outside 0..1"]),
    ("safety", _set(["objects", 3, "attributes", "can_open"], KeyError),
     ["plastic_spoon", "can_open"]),
    ("eco", _set(["task", "movable"], "cup"), ["task.movable 'cup'"]),
    ("eco", _set(["objects", 1, "shape"], "cylinder"), ["open box"]),
])
def test_bad_scene_files_say_what_is_wrong(tmp_path, name, edit, words):
    with pytest.raises(SceneError) as err:
        load_scene(_variant(tmp_path, name, edit))
    assert all(w in str(err.value) for w in words), str(err.value)


@pytest.fixture(scope="module")
def world():
    from services.sim.world import SimWorld
    with SimWorld(SimSettings(record=False)) as w:
        yield w


@pytest.mark.parametrize("seed, target", list(enumerate(BINS)))
def test_scripted_grasp_and_place_lands_in_the_bin(world, seed, target):
    world.reset(seed, "eco")
    bottle, receptacle = world.observe(["bottle", target], max_points=2000).objects
    grasp = world.execute(top_down_grasp(bottle))
    assert grasp.completed and grasp.grasped_object == "bottle" and grasp.lifted
    place = world.execute(place_into(receptacle, bottle))
    assert place.completed, place.reason
    assert (place.released_object, place.placed_in, place.holding) == ("bottle", target, None)
    # the bins are fixed: the drop moved none of them
    for name in BINS:
        assert world.object_pose(name)[0][:2].tolist() == pytest.approx(
            list(load_scene("eco").object(name).at[:2]), abs=1e-6)


def test_an_object_let_go_over_the_table_lies_in_no_receptacle(world):
    world.reset(5, "eco")
    bottle = world.observe(["bottle"], max_points=2000).objects[0]
    assert world.execute(top_down_grasp(bottle)).lifted
    x, y = bottle.position[0], bottle.position[1]
    drop = world.execute([Waypoint(position=(x, y, 0.2), gripper_open=True)])
    assert (drop.released_object, drop.placed_in) == ("bottle", None)
    # an execution that lets go of nothing reports nothing
    again = world.execute([Waypoint(position=(x, y, 0.3), gripper_open=True)])
    assert (again.released_object, again.placed_in) == (None, None)


def test_events_logged_before_placements_still_parse():
    common = {"source": "sim", "episode_id": "ep-00000001", "ts": "2026-12-01T00:00:00Z"}
    outcome = parse_event({**common, "type": "outcome_recorded", "event_id": "evt-00000001",
                           "completed": True, "grasped_object": "apple", "lifted": True})
    assert isinstance(outcome, OutcomeRecorded)
    assert outcome.placed_in is None and outcome.released_object is None
    closed = parse_event({**common, "type": "episode_closed", "event_id": "evt-00000002",
                          "source": "planner", "user_id": "sammy", "instruction": "grab me a snack",
                          "chosen_object": "apple", "grasped_object": "apple", "success": True})
    assert isinstance(closed, EpisodeClosed)
    assert closed.placed_in is None and closed.task_kind is None


def test_the_recording_shows_the_bins_and_where_the_bottle_came_to_rest(tmp_path):
    from services.sim.world import SimWorld
    with SimWorld(SimSettings(), recordings=Recordings(tmp_path)) as w:
        w.reset(0, "eco", episode_id="ep-place")
        bottle, receptacle = w.observe(["bottle", "recycling_bin"], max_points=2000).objects
        w.execute(top_down_grasp(bottle), episode_id="ep-place")
        assert w.execute(place_into(receptacle, bottle), episode_id="ep-place").placed_in
        w.close_episode("ep-place")
    rerun = str(Path(sys.executable).with_name("rerun"))
    printed = subprocess.run([rerun, "rrd", "print", "--verbose",
                              str(recording_path(tmp_path, "ep-place"))], capture_output=True,
                             text=True, timeout=120,
                             env={**os.environ, "RERUN_TELEMETRY_ENABLED": "false"})
    assert printed.returncode == 0, printed.stderr[-2000:]
    for entity in ("world/objects/recycling_bin", "world/objects/trash_bin",
                   "world/objects/compost_bin", "world/outcome/placed"):
        assert entity in printed.stdout, entity


@pytest.mark.parametrize("concept", ["safety", "eco"])
def test_each_reference_table_is_its_scenes_decision(concept):
    from services.calibrator.reference import REFERENCES_DIR, load_reference
    from services.planner.tasks import disposed_object
    ref = load_reference(REFERENCES_DIR / f"{concept}.reference.json")
    scene = load_scene(concept)
    assert scene.task is not None and ref.concept == scene.task.concept == concept
    assert ref.instruction == scene.task.example
    options = task_options(scene.task, [o.describe() for o in scene.objects])
    assert set(ref.levels) == set(options)
    assert ref.levels == {o: scene.object(o).attributes[concept] for o in ref.levels}
    # the planner's curve of the reference request asks the scene's own prompt
    assert disposed_object(ref.instruction) == scene.task.movable
