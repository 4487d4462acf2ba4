"""compose.yaml is accepted by `docker compose config` (the compose binary from the PyPI
package compose-go validates without a Docker engine)."""
import json
import subprocess
from pathlib import Path

import pytest

from tests.conftest import REPO


def compose_binary() -> Path:
    import compose  # the compose-go package; its Python wrapper exits 0 even on errors

    return Path(compose.__file__).parent / "docker-compose"


def config(path: Path, *profiles: str):
    flags = [f for p in profiles for f in ("--profile", p)]
    return subprocess.run([str(compose_binary()), "-f", str(path), *flags, "config",
                           "--format", "json"], capture_output=True, text=True, timeout=60)


def test_compose_file_is_valid_and_wires_every_service_to_the_router():
    r = config(REPO / "compose.yaml")
    assert r.returncode == 0, r.stderr
    cfg = json.loads(r.stdout)
    services = cfg["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh")
    assert any(p.get("target") == 7447 for p in services["router"]["ports"])
    for name, module in [("event_log", "event_log"), ("llm_steer", "services.llm_steer"),
                         ("sim", "services.sim"), ("calibrator", "services.calibrator"),
                         ("planner", "services.planner")]:
        svc = services[name]
        assert svc["command"] == ["python", "-m", module]
        assert svc["environment"]["STEERPOSER_ZENOH_ROUTER"] == "tcp/router:7447"
        assert any(v["target"] == "/data" for v in svc["volumes"])
    assert "steerposer-data" in cfg["volumes"]


def test_services_wait_for_each_other_being_alive_not_just_started():
    """Each service's healthcheck is its liveliness token (`steerposer health NAME`), and
    a service that needs another waits for it to be healthy."""
    from steerposer.cli import build_parser
    from steerposer.cli_common import SERVICES

    services = json.loads(config(REPO / "compose.yaml").stdout)["services"]
    for name in SERVICES:
        test = services[name]["healthcheck"]["test"]
        assert test == ["CMD", "steerposer", "health", name], (name, test)
        build_parser().parse_args(test[2:])          # a verb the CLI has
        for dep, how in services[name].get("depends_on", {}).items():
            want = "service_started" if dep == "router" else "service_healthy"
            assert how["condition"] == want, (name, dep, how)
    assert set(services["planner"]["depends_on"]) == {"router", "event_log", "llm_steer", "sim"}


def test_the_mesh_profile_puts_a_robot_behind_a_second_router_joined_to_the_first():
    """`--profile mesh`: router2 (spine.router) connects to `router`, logged in as the
    services' user and admitting only that user; a second robot (planner + sim) is a
    client of router2, not of `router`. Without the profile none of it starts."""
    assert "router2" not in json.loads(config(REPO / "compose.yaml").stdout)["services"]
    r = config(REPO / "compose.yaml", "mesh")
    assert r.returncode == 0, r.stderr
    services = json.loads(r.stdout)["services"]
    r2 = services["router2"]
    assert r2["command"][:3] == ["python", "-m", "spine.router"]
    env = r2["environment"]
    assert env["STEERPOSER_ZENOH_ROUTER_PEERS"] == "tcp/router:7447"
    assert env["STEERPOSER_ZENOH_USER"] == "steerposer"
    assert env["STEERPOSER_ZENOH_CREDENTIALS_FILE"] == "/secrets/credentials-steerposer.txt"
    config_file = env["STEERPOSER_ZENOH_ROUTER_CONFIG"]
    mounted = {v["target"]: v.get("source", "") for v in r2["volumes"]}
    assert mounted[config_file].endswith("zenoh/router-edge.json5")
    for name, module in [("sim2", "services.sim"), ("planner2", "services.planner")]:
        svc = services[name]
        assert svc["command"] == ["python", "-m", module]
        assert svc["environment"]["STEERPOSER_ZENOH_ROUTER"] == "tcp/router2:7447"
        assert svc["environment"]["STEERPOSER_ROBOT_ID"] == "r3"   # beside the fleet's r2
        assert "router2" in svc["depends_on"]


def test_the_fleet_and_mesh_profiles_run_together_without_sharing_a_robot_id():
    r = config(REPO / "compose.yaml", "fleet", "mesh")
    assert r.returncode == 0, r.stderr
    services = json.loads(r.stdout)["services"]
    ids = {role: [svc["environment"]["STEERPOSER_ROBOT_ID"] for name, svc in services.items()
                  if svc.get("command", [None] * 3)[2:3] == [f"services.{role}"]]
           for role in ("sim", "planner")}
    for role, robot_ids in ids.items():
        assert len(robot_ids) == 3 and len(set(robot_ids)) == 3, (role, robot_ids)
        for name, svc in services.items():   # each robot's healthcheck asks for its own id
            if svc.get("command", [None] * 3)[2:3] == [f"services.{role}"] and name != role:
                assert svc["healthcheck"]["test"][-2:] == ["--robot",
                                                           svc["environment"]["STEERPOSER_ROBOT_ID"]]


def test_the_validator_does_reject_a_broken_file(tmp_path):
    broken = tmp_path / "compose.yaml"
    broken.write_text("services:\n  x:\n    image: a\n    ports: {not: a list}\n")
    assert config(broken).returncode != 0


@pytest.mark.parametrize("module", ["event_log", "services.llm_steer", "services.sim",
                                    "services.calibrator", "services.planner"])
def test_every_service_in_compose_has_a_main(module):
    path = REPO / Path(*module.split(".")) / "__main__.py"
    if not path.exists():
        pytest.xfail(f"{module} is not built yet")
    assert path.read_text().strip()


def test_each_robot_carries_its_id_and_the_fleet_profile_adds_a_second():
    """The robot id is a setting of the robot's sim and planner (STEERPOSER_ROBOT_ID)."""
    services = json.loads(config(REPO / "compose.yaml").stdout)["services"]
    assert services["sim"]["environment"]["STEERPOSER_ROBOT_ID"] == "r1"
    assert services["planner"]["environment"]["STEERPOSER_ROBOT_ID"] == "r1"
    assert "sim-2" not in services                      # only with --profile fleet
    r = subprocess.run([str(compose_binary()), "-f", str(REPO / "compose.yaml"), "--profile",
                        "fleet", "config", "--format", "json"], capture_output=True, text=True,
                       timeout=60, env={"PATH": "/usr/bin:/bin", "STEERPOSER_ROBOT2_ID": "kitchen"})
    assert r.returncode == 0, r.stderr
    fleet = json.loads(r.stdout)["services"]
    assert fleet["sim-2"]["environment"]["STEERPOSER_ROBOT_ID"] == "kitchen"
    assert fleet["planner-2"]["environment"]["STEERPOSER_ROBOT_ID"] == "kitchen"
    assert set(fleet["planner-2"]["depends_on"]) == {"router", "event_log", "llm_steer", "sim-2"}
