"""Path arguments cannot escape the data directory (issue 8, item 2).

Names that reach the file system from the bus (episode ids in recording file names,
concept names in vector file names, scene names) are checked by the schemas; paths
given over the bus are refused. Hypothesis generates the hostile names.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import TypeAdapter, ValidationError

from schemas.events import NAME_PATTERN, ConceptName, EpisodeId, UserId
from schemas.sim import RESET_KEY, ResetReply, ResetRequest
from spine.errors import RequestFailed
from tests.security.fuzzing import JsonRequest

STEERPOSER = str(Path(sys.executable).parent / "steerposer")
TRAVERSAL = ["..", "../x", "../../etc/passwd", "/etc/passwd", "a/../../b", "a/b", "a\\..\\b",
             "./x", "x\x00y", "~root", "%2e%2e%2fx", "a/./b", "\u2215etc", "..\u2215x",
             "\uff0e\uff0e/x", " ../x", "x\n/../y", "*", "**", "a$b", "a?b", "a#b", ""]

hostile_names = st.one_of(
    st.sampled_from(TRAVERSAL),
    st.from_regex(NAME_PATTERN, fullmatch=True),
    st.lists(st.sampled_from(["..", ".", "/", "\\", "a", "\x00", "~", "-", "_", "\u2215"]),
             min_size=1, max_size=12).map("".join),
    st.text(max_size=80),
)
ADAPTERS = {"episode": TypeAdapter(EpisodeId), "user": TypeAdapter(UserId),
            "concept": TypeAdapter(ConceptName)}


def accepted(kind: str, name: str) -> bool:
    try:
        ADAPTERS[kind].validate_python(name)
        return True
    except ValidationError:
        return False


def inside(path: Path, directory: Path) -> bool:
    return path.resolve().is_relative_to(directory.resolve()) and path.parent.resolve() == \
        directory.resolve()


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=hostile_names)
def test_every_name_the_schemas_accept_stays_in_its_directory(tmp_path_factory, name):
    from services.planner.recording import recording_path as planner_recording
    from services.sim.recording import recording_path as sim_recording

    data = Path("/srv/steerposer-data")
    if accepted("episode", name):
        for path in (sim_recording(data, name), planner_recording(data, name)):
            assert inside(path, data / "recordings"), (name, path)
    if accepted("concept", name):
        for path in (data / "vectors" / f"{name}.safetensors", data / "vectors" / f"{name}.json"):
            assert inside(path, data / "vectors"), (name, path)
    for kind in ADAPTERS:
        if accepted(kind, name):
            assert "/" not in name and "\\" not in name and "\x00" not in name
            assert not name.startswith(".") and name not in ("..", ".")


def test_the_traversal_names_are_refused_by_every_id_type():
    for name in TRAVERSAL:
        for kind in ADAPTERS:
            assert not accepted(kind, name), (kind, name)


def test_vector_files_use_the_same_rule():
    from services.llm_steer.vectors import vector_paths

    d = Path("/srv/v")
    for name in ("healthiness", "eco.v2", "a-b_c"):
        assert all(inside(p, d) for p in vector_paths(d, name))


def test_sim_refuses_scene_paths_over_the_bus(bus, service):
    service("services.sim", alive="sim", bus=bus, env={"STEERPOSER_SIM_RECORD": "false"})
    for scene in ("../../../etc/passwd", "/etc/passwd", "snacks/../../x", "./snacks.json",
                  "/proc/self/environ", "snacks.json"):
        with pytest.raises(RequestFailed) as e:
            bus.request(RESET_KEY, ResetRequest(scene=scene), ResetReply, timeout=30)
        assert e.value.code == "invalid_scene", (scene, e.value)
        assert "root:" not in e.value.message
    with pytest.raises(RequestFailed) as e:  # ids with a '/' never reach the handler
        bus.request(RESET_KEY, JsonRequest({"episode_id": "../../x"}), ResetReply, timeout=30)
    assert e.value.code == "bad_request"
    assert bus.request(RESET_KEY, ResetRequest(scene="snacks", seed=1), ResetReply,
                       timeout=60).objects  # and a name still works


@pytest.mark.parametrize("args", [
    ["replay", "--user", "../x"], ["replay", "--episode", "/etc/passwd"],
    ["rate", "../../x", "--user", "u", "--score", "like"],
    ["alpha", "--user", "a/b"],
])
def test_cli_refuses_path_like_ids(args, zenoh_router):
    r = subprocess.run([STEERPOSER, *args], capture_output=True, text=True, timeout=60,
                       env=os.environ.copy())
    assert r.returncode == 2, (args, r.returncode, r.stderr)
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_llm_steer_refuses_dataset_paths_outside_the_data_dir(steer_engine, tmp_path):
    from schemas.llm import VectorsRequest
    from services.llm_steer.service import LlmSteerService
    from spine.errors import ServiceError

    outside = tmp_path / "someone_elses.json"
    outside.write_text(json.dumps([{"input": "x", "compliant_continuation": "a",
                                    "non_compliant_continuation": "b"}] * 4))
    svc = LlmSteerService(steer_engine, bus=None)
    refused = {}
    for path in ("/etc/passwd", "/etc/does-not-exist", str(outside)):
        try:
            svc._guard(svc.vectors)(VectorsRequest(action="train", concept="probe",
                                                   dataset_path=path))
            refused[path] = None
        except ServiceError as e:
            refused[path] = e.message
    # refused without saying whether the file exists or what it holds
    assert all(m is not None and path not in m for path, m in refused.items()), refused
    assert len(set(refused.values())) == 1, refused
    # '..' out of the served folder is outside; a file in it is served.
    data = steer_engine.common.data_dir
    with pytest.raises(ServiceError):
        svc._served_dataset(str(data / "datasets" / ".." / ".." / "x.json"))
    inside = data / "datasets" / "mine.json"
    assert svc._served_dataset(str(inside)) == inside.resolve()
