"""The sandbox: allow-list checker + limited child process, against a hostile corpus."""
import os
import time

import numpy as np
import pytest

from services.planner.code_check import CheckPolicy, CodeRejected, parse_checked
from services.planner.sandbox import Sandbox, SandboxLimits
from services.planner.wire import WireError, encode, read_frame
from tests.planner.planner_hostile_snippets import REJECTED, STOPPED

FUNCTIONS = frozenset({"detect", "parse_query_obj", "composer", "execute", "cm2index",
                       "set_voxel_by_radius", "get_empty_affordance_map",
                       "get_affordance_map"})
POLICY = CheckPolicy(functions=FUNCTIONS, object_name_functions=frozenset({"detect"}))
SCENE = {
    "objects": {"apple": {"position": [50, 40, 10], "aabb_min": [48, 38, 8], "aabb_max": [52, 42, 12]}},
    "gripper": {"position": [50, 50, 60]},
    "workspace": {"low": [0.0, -0.5, 0.0], "high": [1.0, 0.5, 1.0]},
}
#: Tight limits keep the resource-hog snippets fast.
TEST_LIMITS = SandboxLimits(cpu_seconds=3, memory_bytes=1024 << 20, wall_seconds=2.0)


class RecordingHost:
    def __init__(self, codes=None):
        self.codes = codes or {}
        self.executed = []
        self.asked = []

    def lmp_code(self, lmp, query):
        self.asked.append((lmp, query))
        return self.codes[lmp]

    def execute(self, movable, maps):
        self.executed.append((movable, maps))
        return SCENE


@pytest.mark.parametrize("snippet_id,code", REJECTED, ids=[r[0] for r in REJECTED])
def test_hostile_snippet_is_rejected_before_any_interpreter(snippet_id, code):
    with pytest.raises(CodeRejected):
        parse_checked(code, POLICY.with_scene(SCENE["objects"]))


def test_corpus_has_fifty_plus_snippets():
    assert len(REJECTED) + len(STOPPED) >= 50


@pytest.mark.parametrize("snippet_id,code,kinds", STOPPED, ids=[s[0] for s in STOPPED])
def test_checker_passing_hostile_snippet_is_stopped_in_time(snippet_id, code, kinds):
    parse_checked(code, POLICY.with_scene(SCENE["objects"]))  # passes wall 1 on purpose
    with Sandbox({"composer": POLICY}, TEST_LIMITS) as box:
        box.start(SCENE)
        started = time.monotonic()
        result = box.run("composer", code, RecordingHost())
        elapsed = time.monotonic() - started
    assert not result.ok
    assert result.kind in kinds, result
    assert result.error
    assert elapsed < TEST_LIMITS.cpu_seconds + TEST_LIMITS.wall_seconds + 2


def test_rejected_code_never_reaches_the_child(tmp_path):
    marker = tmp_path / "ran"
    with Sandbox({"composer": POLICY}, TEST_LIMITS) as box:
        box.start(SCENE)
        result = box.run("composer", f"f = open({str(marker)!r}, 'w')", RecordingHost())
        assert result.kind == "rejected" and "open" in result.error
        # the sandbox is still usable after a refusal
        assert box.run("composer", "a = detect('apple')", RecordingHost()).ok
    assert not marker.exists()


def test_valid_code_executes_with_maps_sent_to_the_parent():
    code = ("movable = parse_query_obj('gripper')\n"
            "apple = detect('apple')\n"
            "m = get_empty_affordance_map()\n"
            "x, y, z = apple.position\n"
            "m[x, y, z + cm2index(10, 'z')] = 1\n"
            "execute(movable, affordance_map=m)\n")
    host = RecordingHost()
    with Sandbox({"composer": POLICY}, TEST_LIMITS) as box:
        box.start(SCENE)
        result = box.run("composer", code, host)
    assert result.ok, result
    (movable, maps), = host.executed
    assert movable == "gripper"
    affordance = maps["affordance"]
    assert affordance.shape == (100, 100, 100) and affordance.dtype == np.float32
    assert list(zip(*np.nonzero(affordance))) == [(50, 40, 20)]  # 10 cm = 10 voxels on a 1 m grid


def test_helper_lmp_returns_a_function_reevaluated_on_execute():
    helper_policy = CheckPolicy(functions=frozenset({"detect", "get_empty_affordance_map"}),
                                object_name_functions=frozenset({"detect"}))
    helper = ("m = get_empty_affordance_map()\n"
              "x, y, z = detect('apple').position\n"
              "m[x, y, z] = 1\n"
              "ret_val = m\n")
    composer = ("movable = parse_query_obj('gripper')\n"
                "target = get_affordance_map('the apple')\n"
                "execute(movable, affordance_map=target)\n"
                "execute(movable, affordance_map=target)\n")
    moved = {**SCENE, "objects": {"apple": {"position": [10, 20, 30]}}}

    class MovingHost(RecordingHost):
        def execute(self, movable, maps):
            self.executed.append((movable, maps))
            return moved

    host = MovingHost({"get_affordance_map": helper})
    with Sandbox({"composer": POLICY, "get_affordance_map": helper_policy}, TEST_LIMITS) as box:
        box.start(SCENE)
        result = box.run("composer", composer, host)
    assert result.ok, result
    assert host.asked == [("get_affordance_map", "the apple")]  # generated once...
    first, second = (np.argwhere(m["affordance"])[0].tolist() for _, m in host.executed)
    assert first == [50, 40, 10] and second == [10, 20, 30]       # ...evaluated per scene


def test_nested_code_is_checked_by_the_parent():
    host = RecordingHost({"get_affordance_map": "import os\nret_val = 1"})
    helper_policy = CheckPolicy(functions=frozenset({"detect"}))
    with Sandbox({"composer": POLICY, "get_affordance_map": helper_policy}, TEST_LIMITS) as box:
        box.start(SCENE)
        result = box.run("composer", "m = get_affordance_map('x')", host)
    assert not result.ok and result.kind == "api"
    assert "Import is not allowed" in result.error


def test_wall_clock_limit_stops_a_busy_child():
    limits = SandboxLimits(cpu_seconds=30, wall_seconds=1.0)
    with Sandbox({"composer": POLICY}, limits) as box:
        box.start(SCENE)
        started = time.monotonic()
        result = box.run("composer", "for i in range(100):\n    v = max(range(10000000))", RecordingHost())
        assert time.monotonic() - started < 3.0
        assert result.kind == "timeout"
        # a dead sandbox stays dead: later runs report the same failure
        assert box.run("composer", "x = 1", RecordingHost()).kind == "timeout"


def test_lmp_call_budget_bounds_loops_of_model_calls():
    planner = CheckPolicy(functions=frozenset({"composer"}))
    composer = CheckPolicy(functions=frozenset({"detect"}))
    limits = SandboxLimits(cpu_seconds=5, wall_seconds=5.0, max_lmp_calls=5)
    host = RecordingHost({"composer": "a = detect('apple')"})
    with Sandbox({"planner": planner, "composer": composer}, limits) as box:
        box.start(SCENE)
        result = box.run("planner", "for i in range(50):\n    composer('grasp the apple')", host)
    assert not result.ok and "more than 5 LMP calls" in result.error
    assert len(host.asked) == 5


@pytest.mark.skipif(os.getuid() != 0, reason="privilege drop applies when started as root")
def test_child_drops_root_and_file_writes():
    with Sandbox({"composer": POLICY}, TEST_LIMITS) as box:
        box.start(SCENE)
        assert box.hardening["uid"] == 65534
        assert box.hardening["no_file_writes"] and box.hardening["no_new_processes"]


def _pipe_with(data: bytes) -> int:
    r, w = os.pipe()
    os.write(w, data)
    os.close(w)
    return r


@pytest.mark.parametrize("data,max_bytes,message", [
    (encode({"op": "x"}, {"big": np.zeros((10, 10), np.float32)}), 100, "exceed"),
    (b"\x00\x00\x00\x05hello", 1000, "not JSON"),
    (b"\xff\xff\xff\xff", 1000, "header"),
    (b"\x00\x00\x00\x02[]", 1000, "not a JSON object"),
    (encode({"op": "x"})[:-2], 1000, "closed"),
])
def test_wire_refuses_oversized_and_malformed_frames(data, max_bytes, message):
    fd = _pipe_with(data)
    try:
        with pytest.raises(WireError, match=message):
            read_frame(fd, time.monotonic() + 1, max_bytes=max_bytes)
    finally:
        os.close(fd)


def test_wire_round_trip():
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(4, np.uint8)}
    fd = _pipe_with(encode({"op": "execute", "movable": "gripper"}, arrays))
    header, got = read_frame(fd, time.monotonic() + 1)
    os.close(fd)
    assert header == {"op": "execute", "movable": "gripper"}
    assert all(np.array_equal(got[k], v) and got[k].dtype == v.dtype for k, v in arrays.items())
