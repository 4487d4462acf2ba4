"""`steerposer sim ...` against the real service."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

STEERPOSER = str(Path(sys.executable).with_name("steerposer"))
pytestmark = pytest.mark.timeout(180)


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([STEERPOSER, "sim", *args], capture_output=True, text=True,
                          env=dict(os.environ), timeout=120)


def test_scenes_are_listed_without_a_service():
    result = run("scenes", "--json")
    assert result.returncode == 0, result.stderr
    scenes = {s["name"]: s for s in json.loads(result.stdout)["scenes"]}
    assert [o["name"] for o in scenes["snacks"]["objects"]] == ["chocolate", "apple", "granola",
                                                               "pasta"]


def test_reset_observe_and_grasp_through_the_cli(service, bus):
    service("services.sim", alive="sim", bus=bus)
    reset = run("reset", "--seed", "3", "--json")
    assert reset.returncode == 0, reset.stderr
    assert json.loads(reset.stdout)["seed"] == 3

    observe = run("observe", "apple", "table", "--json")
    assert observe.returncode == 0, observe.stderr
    apple = json.loads(observe.stdout)["objects"][0]
    assert apple["name"] == "apple" and apple["points"] == [] and apple["n_points"] > 50

    grasp = run("grasp", "apple", "--json")
    assert grasp.returncode == 0, grasp.stderr
    outcome = json.loads(grasp.stdout)
    assert outcome["grasped_object"] == "apple" and outcome["lifted"] and outcome["completed"]

    missing = run("observe", "banana")
    assert missing.returncode == 1 and "no object named 'banana'" in missing.stderr
    bad = run("reset", "--seed", "-4")
    assert bad.returncode == 2 and "seed" in bad.stderr

    # the eco scene: a scripted grasp-and-place, and a "receptacle" that is none
    assert run("reset", "--scene", "eco", "--seed", "1").returncode == 0
    refused = run("grasp", "bottle", "--into", "bottle")
    assert refused.returncode == 2 and "not a receptacle" in refused.stderr
    placed = run("grasp", "bottle", "--into", "trash_bin", "--json")
    assert placed.returncode == 0, placed.stderr
    place = json.loads(placed.stdout)["place"]
    assert (place["released_object"], place["placed_in"]) == ("bottle", "trash_bin")
