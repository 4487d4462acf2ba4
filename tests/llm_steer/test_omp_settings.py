"""How long torch's OpenMP threads spin (llm_steer's ``omp_spin_count``), and who sets it."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
from pydantic import ValidationError

from services.llm_steer.settings import LlmSteerSettings, omp_environment
from steerposer.cli import fleet_environment


@pytest.fixture
def clean_omp(monkeypatch):
    for var in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "STEERPOSER_LLM_OMP_SPIN_COUNT"):
        monkeypatch.delenv(var, raising=False)


def test_the_setting_becomes_libgomps_spin_count_unless_one_is_set(clean_omp, monkeypatch):
    assert LlmSteerSettings().omp_spin_count == 10_000
    omp_environment()
    assert os.environ["GOMP_SPINCOUNT"] == "10000"
    monkeypatch.setenv("GOMP_SPINCOUNT", "77")
    omp_environment(LlmSteerSettings(omp_spin_count=5))
    assert os.environ["GOMP_SPINCOUNT"] == "77"           # the user's own value wins
    monkeypatch.delenv("GOMP_SPINCOUNT")
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    omp_environment()
    assert "GOMP_SPINCOUNT" not in os.environ              # so does a wait policy
    with pytest.raises(ValidationError):
        LlmSteerSettings(omp_spin_count=-1)


@pytest.mark.parametrize("setting,spins", [(None, "10000"), ("0", "0"), ("1234", "1234")])
def test_the_service_process_hands_it_to_libgomp_before_torch_loads(tmp_path, setting, spins):
    """What libgomp itself read (OMP_DISPLAY_ENV prints its settings when torch loads it),
    from a ``python -m services.llm_steer`` that then stops at a model it cannot find."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY", "STEERPOSER_LLM_OMP_SPIN_COUNT")}
    env.update(OMP_DISPLAY_ENV="VERBOSE", STEERPOSER_DATA_DIR=str(tmp_path),
               STEERPOSER_LLM_MODEL=str(tmp_path / "no-model"))
    if setting is not None:
        env["STEERPOSER_LLM_OMP_SPIN_COUNT"] = setting
    r = subprocess.run([sys.executable, "-m", "services.llm_steer"], capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == 1 and "not a local Hugging Face model directory" in r.stderr, r.stderr
    assert f"GOMP_SPINCOUNT = '{spins}'" in r.stderr, r.stderr


def test_a_fleet_lets_llm_steers_threads_sleep():
    assert fleet_environment("llm_steer", 1, {}) is None
    assert fleet_environment("llm_steer", 3, {"A": "1"}) == {
        "A": "1", "STEERPOSER_LLM_OMP_SPIN_COUNT": "0"}
    assert fleet_environment("llm_steer", 3, {"STEERPOSER_LLM_OMP_SPIN_COUNT": "500"}) is None
    assert fleet_environment("calibrator", 3, {}) is None
