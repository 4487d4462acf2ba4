"""Fixtures for llm_steer's tests: the real default model, loaded once per session.

The de-quantized model is cached in <repo>/data/models (git-ignored) so repeated runs
load it in about a second; a fresh clone pays the ~30 s de-quantization once. Vectors and
every other file a test writes go to a per-session temporary data dir.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def llm_data_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("llm_data")


@pytest.fixture(scope="session")
def engine(llm_data_dir, steer_engine):
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings

    cache = Path(os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or REPO / "data" / "models")
    # One torch thread: on a shared 2-core machine it is faster than two (no OpenMP
    # spin-waiting against other processes), and the suite runs other services alongside.
    # No result store: tests count forward passes, and results another run kept on disk
    # would answer them (tests/llm_steer/test_result_store.py gives one its own file).
    settings = LlmSteerSettings(model_cache_dir=str(cache), max_prompt_tokens=512, threads=1,
                                result_store=False)
    # Healthiness only (the tests that need a vector use it; the others train their own),
    # the session's copy: training it again here cost ~20 s of the suite.
    shutil.copytree(steer_engine.vectors_dir, llm_data_dir / "vectors")
    # and the session's loaded model (steering hooks are per call, so sharing is safe)
    eng = SteerEngine(settings=settings, common=CommonSettings(data_dir=llm_data_dir),
                      lm=steer_engine.lm)
    assert "healthiness" in eng.vectors, "the session's healthiness vector did not load"
    return eng
