"""Rerun recordings: one per episode under <data_dir>/recordings, valid for `rerun rrd verify`."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from schemas.grasping import top_down_grasp
from services.sim.recording import Recordings, recording_path
from services.sim.settings import SimSettings
from services.sim.world import SimWorld

RERUN = str(Path(sys.executable).with_name("rerun"))
ENV = {**os.environ, "RERUN_TELEMETRY_ENABLED": "false"}


def rrd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([RERUN, "rrd", *args], capture_output=True, text=True, env=ENV,
                          timeout=120)


def test_each_episode_gets_a_recording_that_rerun_verifies(tmp_path):
    with SimWorld(SimSettings(), recordings=Recordings(tmp_path)) as world:
        world.reset(3, episode_id="ep-first")
        obs = world.observe(["apple", "gripper", "table"]).objects[0]
        outcome = world.execute(top_down_grasp(obs), episode_id="ep-first")
        assert outcome.completed
        # a second episode, named only at execute
        world.reset(4)
        obs = world.observe(["pasta"]).objects[0]
        world.execute(top_down_grasp(obs), episode_id="ep-second")
    first = recording_path(tmp_path, "ep-first")
    second = recording_path(tmp_path, "ep-second")
    assert first == tmp_path / "recordings" / "ep-first.sim.rrd"
    for path in (first, second):
        assert path.stat().st_size > 10_000
        result = rrd("verify", str(path))
        assert result.returncode == 0, result.stderr[-2000:]

    printed = rrd("print", "--verbose", str(first))
    assert printed.returncode == 0, printed.stderr[-2000:]
    text = printed.stdout
    assert '"ep-first"' in text and '"steerposer"' in text   # recording id, application id
    for entity in ("world/objects/apple", "world/robot/ee_path", "world/robot/ee",
                   "world/cameras/front/rgb", "world/cameras/front/depth",
                   "world/perception/apple", "world/table"):
        assert entity in text, entity

