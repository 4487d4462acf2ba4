"""Scenes are data: loading, validation, seeded non-overlapping placement, determinism."""
from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pybullet as pb
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.events import Waypoint
from services.sim.scene import (
    GRIPPER_MAX_OPENING,
    SceneError,
    list_scenes,
    listing_order,
    load_scene,
    sample_placements,
)
from services.sim.settings import SimSettings
from services.sim.world import SimWorld
from tests.sim.conftest import SNACKS


def test_shipped_scenes_load_and_the_default_has_the_four_snacks():
    assert {"snacks", "kitchen"} <= set(list_scenes())
    scene = load_scene()
    assert scene.name == "snacks"
    assert [o.name for o in scene.objects] == list(SNACKS)
    # distinct looks: no two snacks share a colour or the same shape and size
    assert len({o.colour for o in scene.objects}) == 4
    assert len({(o.shape, o.size) for o in scene.objects}) == 4
    assert len({o.shape for o in scene.objects}) >= 3
    for obj in scene.objects:
        assert 0.0 <= obj.attributes["healthiness"] <= 1.0
        # graspable top-down: some horizontal extent fits between the fingers
        assert min(obj.size[0], obj.size[1]) < GRIPPER_MAX_OPENING - 0.01


def test_kitchen_scene_carries_the_other_concepts():
    scene = load_scene("kitchen")
    attrs = {o.name: o.attributes for o in scene.objects}
    assert attrs["knife"]["sharpness"] > attrs["spoon"]["sharpness"]
    assert attrs["plastic_cup"]["reusable"] is False and attrs["metal_cup"]["reusable"] is True


def _assert_clear(scene, placements):
    # pinned objects (a scene's receptacles, `at`) stand where the file puts them; the
    # others keep min_gap from everything and stay in the placement region
    for (a, pa), (b, pb_) in itertools.combinations(zip(scene.objects, placements), 2):
        if a.at is not None and b.at is not None:
            continue
        gap = math.hypot(pa.x - pb_.x, pa.y - pb_.y) - a.footprint_radius - b.footprint_radius
        assert gap >= scene.placement.min_gap - 1e-9, (a.name, b.name, gap)
    for spec, p in zip(scene.objects, placements):
        if spec.at is None:
            assert scene.placement.x[0] <= p.x <= scene.placement.x[1]
            assert scene.placement.y[0] <= p.y <= scene.placement.y[1]


@pytest.mark.parametrize("name", ["snacks", "kitchen", "safety", "eco"])
def test_every_shipped_scene_places_at_every_seed_without_overlap(name):
    # 0..999 covers kitchen's seed 483, where the objects placed first left the metal cup
    # no room (a SceneError at reset) until a stuck placement started again
    scene = load_scene(name)
    for seed in range(1000):
        _assert_clear(scene, sample_placements(scene, seed))


def test_a_stuck_placement_starts_again_and_a_placement_that_never_fits_says_so():
    scene = load_scene("kitchen")
    with pytest.raises(SceneError, match=r"no room for 'metal_cup'.*seed 483"):
        sample_placements(scene, 483, restarts=0)      # the old behaviour
    again = sample_placements(scene, 483)
    _assert_clear(scene, again)
    assert again == sample_placements(scene, 483)      # still a function of the seed
    crowded = scene.model_copy(update={"placement": scene.placement.model_copy(
        update={"x": (0.40, 0.45), "y": (-0.02, 0.02)})})
    with pytest.raises(SceneError, match=r"no room for .* 50 fresh starts"):
        sample_placements(crowded, 0, max_tries=50)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**31 - 1))
def test_placement_is_a_function_of_the_seed(seed):
    scene = load_scene()
    first, second = sample_placements(scene, seed), sample_placements(scene, seed)
    assert first == second
    _assert_clear(scene, first)


def test_different_seeds_give_different_scenes():
    scene = load_scene()
    layouts = {tuple((round(p.x, 6), round(p.y, 6)) for p in sample_placements(scene, s))
               for s in range(20)}
    assert len(layouts) == 20


def _write(tmp_path, data) -> str:
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return str(path)


BOX = {"name": "box", "shape": "box", "size": [0.05, 0.05, 0.05]}


@pytest.mark.parametrize("data, message", [
    ("{not json", "not readable JSON"),
    ({"name": "s", "objects": []}, "objects"),
    ({"name": "s", "objects": [BOX, BOX]}, "unique"),
    ({"name": "s", "objects": [{**BOX, "shape": "sphere", "size": [0.05, 0.05, 0.06]}]},
     "sphere"),
    ({"name": "s", "objects": [{**BOX, "shape": "cone"}]}, "shape"),
    ({"name": "s", "objects": [{**BOX, "size": [0.05, 0.05, 3.0]}]}, "size"),
    ({"name": "s", "objects": [{**BOX, "name": "gripper"}]}, "reserved"),
    ({"name": "s", "objects": [{**BOX, "colour": [2, 0, 0, 1]}]}, "colour"),
    ({"name": "s", "objects": [{**BOX, "mass": -1}]}, "mass"),
    ({"name": "s", "objects": [{**BOX, "smell": "nice"}]}, "smell"),
])
def test_bad_scene_files_are_rejected_with_the_reason(tmp_path, data, message):
    with pytest.raises(SceneError, match=message):
        load_scene(_write(tmp_path, data))


def test_a_users_scene_in_the_data_dir_is_found_by_name(tmp_path, monkeypatch):
    monkeypatch.setenv("STEERPOSER_DATA_DIR", str(tmp_path))
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "mine.json").write_text(json.dumps({"name": "mine",
                                                               "objects": [BOX]}))
    assert "mine" in list_scenes([tmp_path / "scenes"])
    with SimWorld(SimSettings(record=False)) as world:
        reply = world.reset(0, "mine")
    assert reply.scene == "mine" and [o.name for o in reply.objects] == ["box"]


def test_unknown_scene_name_lists_the_shipped_ones():
    with pytest.raises(SceneError, match=r"unknown scene 'nope'.*snacks"):
        load_scene("nope")


def test_a_region_too_small_for_the_objects_says_so(tmp_path):
    objects = [{**BOX, "name": f"box{i}"} for i in range(6)]
    path = _write(tmp_path, {"name": "s", "objects": objects,
                             "placement": {"x": [0.5, 0.55], "y": [0.0, 0.05]}})
    with pytest.raises(SceneError, match="no room"):
        sample_placements(load_scene(path), seed=1)


# --- in the physics world -----------------------------------------------------------
def _poses(world):
    return {n: np.concatenate(world.object_pose(n)) for n in world.object_names()}


def test_same_seed_gives_identical_object_poses_even_after_the_robot_moved(world):
    world.reset(7)
    before = _poses(world)
    # disturb everything: move the robot through the scene and grab something
    world.execute([Waypoint(position=(0.5, 0.0, 0.08), gripper_open=False),
                   Waypoint(position=(0.4, 0.2, 0.3))])
    world.reset(3)
    world.reset(7)
    after = _poses(world)
    for name in before:
        np.testing.assert_allclose(after[name], before[name], atol=1e-9, err_msg=name)


def test_objects_rest_on_the_table_where_the_seed_put_them_untouched(world):
    for seed in range(5):
        world.reset(seed)
        placements = {p.name: p for p in sample_placements(world.scene, seed)}
        for name, obj in world.objects.items():
            pos, _ = world.object_pose(name)
            assert math.hypot(pos[0] - placements[name].x, pos[1] - placements[name].y) < 0.002
            assert abs(pos[2] - obj.spec.size[2] / 2) < 0.003, name
        bodies = [o.body for o in world.objects.values()]
        for a, b in itertools.combinations(bodies, 2):
            assert not pb.getContactPoints(a, b, physicsClientId=world.client)


def test_reset_reply_describes_the_scene(world):
    reply = world.reset(2, "kitchen")
    assert reply.scene == "kitchen" and reply.seed == 2
    assert {o.name for o in reply.objects} == {"knife", "spoon", "plastic_cup", "metal_cup",
                                              "apple"}
    assert reply.workspace.voxels == (100, 100, 100)
    assert reply.table.top_z == 0.0


# --- the order a reset lists the objects in (issue 12) ------------------------------
def test_listing_order_is_a_seeded_shuffle_of_the_scenes_objects():
    for name in ("snacks", "kitchen"):
        scene = load_scene(name)
        names = [o.name for o in scene.objects]
        for seed in range(20):
            order = listing_order(scene, seed)
            assert order == listing_order(scene, seed)
            assert sorted(order) == sorted(names)
        assert listing_order(scene, 3, shuffle=False) == names


def test_listing_order_is_the_same_in_another_process_whatever_its_hash_seed():
    code = ("from services.sim.scene import listing_order, load_scene\n"
            "print([listing_order(load_scene(n), s) for n in ('snacks', 'kitchen') "
            "for s in range(20)])")
    root = Path(__file__).resolve().parents[2]
    outputs = {subprocess.run([sys.executable, "-c", code], cwd=root, check=True, text=True,
                              capture_output=True,
                              env={**os.environ, "PYTHONHASHSEED": hash_seed}).stdout
               for hash_seed in ("0", "12345")}
    here = repr([listing_order(load_scene(n), s) for n in ("snacks", "kitchen")
                 for s in range(20)])
    assert outputs == {here + "\n"}


def test_same_seed_lists_the_objects_in_the_same_order(world):
    first = world.reset(5).listed
    world.reset(6)
    reply = world.reset(5)
    assert first == reply.listed == world.object_names()
    assert sorted(first) == sorted(SNACKS)
    # the objects themselves stay in the file's order (the code LMPs' order)
    assert [o.name for o in reply.objects] == list(SNACKS)


@pytest.mark.parametrize("name", ["snacks", "kitchen"])
def test_every_object_is_listed_first_for_some_seed(world, name):
    firsts = [world.reset(seed, name).listed[0] for seed in range(20)]
    assert set(firsts) == {o.name for o in load_scene(name).objects}  # so not always one


def test_the_shuffle_changes_the_listing_not_the_poses(world):
    with SimWorld(SimSettings(record=False, shuffle_order=False)) as fixed:
        shuffled_somewhere = False
        for seed in (0, 1, 4, 7):
            in_file_order = fixed.reset(seed).listed
            listed = world.reset(seed).listed
            assert in_file_order == list(SNACKS)
            assert sorted(listed) == sorted(SNACKS)
            shuffled_somewhere |= listed != in_file_order
            poses, fixed_poses = _poses(world), _poses(fixed)
            placements = {p.name: p for p in sample_placements(world.scene, seed)}
            for obj in SNACKS:
                np.testing.assert_allclose(poses[obj], fixed_poses[obj], atol=1e-9,
                                           err_msg=f"seed {seed}: {obj}")
                assert math.hypot(poses[obj][0] - placements[obj].x,
                                  poses[obj][1] - placements[obj].y) < 0.002
        assert shuffled_somewhere
