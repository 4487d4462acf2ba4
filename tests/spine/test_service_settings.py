"""Every process's ``python -m``: a setting that does not parse is one line naming the
environment variable, and exit 2, before the process touches the bus or the data dir."""
import os
import subprocess
import sys

import pytest

# (module, a variable of its own that does not parse, the line it must print)
OWN = [
    ("event_log", "STEERPOSER_LOG_COMPACT_INTERVAL", "-5",
     "event_log: bad settings: STEERPOSER_LOG_COMPACT_INTERVAL: Input should be greater than 0"),
    ("services.calibrator", "STEERPOSER_CALIBRATOR_EPS", "-1",
     "calibrator: bad settings: STEERPOSER_CALIBRATOR_EPS: Input should be greater than 0"),
    ("services.llm_steer", "STEERPOSER_LLM_THREADS", "abc",
     "llm_steer: bad settings: STEERPOSER_LLM_THREADS: Input should be a valid integer"),
    ("services.llm_steer", "STEERPOSER_LLM_OMP_SPIN_COUNT", "-5",
     "llm_steer: bad settings: STEERPOSER_LLM_OMP_SPIN_COUNT: Input should be greater than or equal to 0"),
    ("services.planner", "STEERPOSER_PLANNER_RECORD", "maybe",
     "planner: bad settings: STEERPOSER_PLANNER_RECORD: Input should be a valid boolean"),
    ("services.sim", "STEERPOSER_SIM_WEB_PORT", "x",
     "sim: bad settings: STEERPOSER_SIM_WEB_PORT: Input should be a valid integer"),
]
MODULES = [m for m, *_ in OWN] + ["spine.router"]


def run(module: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **env})


def assert_one_line(r: subprocess.CompletedProcess, line: str) -> None:
    assert r.returncode == 2, r
    assert "Traceback" not in r.stderr, r.stderr
    told = [s for s in r.stderr.splitlines() if "bad settings" in s]
    assert len(told) == 1 and told[0].startswith(line), r.stderr


@pytest.mark.parametrize("module,var,value,line", OWN, ids=[f"{m}-{v}" for m, v, *_ in OWN])
def test_a_bad_setting_of_its_own_is_one_line_and_exit_2(data_dir, module, var, value, line):
    r = run(module, {var: value})
    assert_one_line(r, line)
    assert not any(data_dir.iterdir()), list(data_dir.iterdir())   # nothing written


@pytest.mark.parametrize("module", MODULES)
def test_a_bad_shared_setting_is_one_line_and_exit_2(data_dir, module):
    r = run(module, {"STEERPOSER_REQUEST_TIMEOUT": "soon"})
    who = module.rsplit(".", 1)[-1]
    assert_one_line(r, f"{who}: bad settings: STEERPOSER_REQUEST_TIMEOUT: "
                       "Input should be a valid number")
    assert not any(data_dir.iterdir()), list(data_dir.iterdir())
