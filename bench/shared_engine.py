"""The engine the in-process benches share: the default model (cache reused) with the
three built-in vectors, trained into the bench's data dir unless already there."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def bench_engine(data_dir: Path | None, prefix: str):
    """(engine, data_dir): ``data_dir`` or a new temporary one named ``prefix``."""
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.settings import LlmSteerSettings
    from spine.settings import CommonSettings

    cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(REPO / "data" / "models")
    data_dir = data_dir or Path(tempfile.mkdtemp(prefix=prefix))
    engine = SteerEngine(LlmSteerSettings(model_cache_dir=cache), CommonSettings(data_dir=data_dir))
    engine.train_builtin([c for c in ("healthiness", "eco", "safety") if c not in engine.vectors],
                         progress=False)
    return engine, data_dir
