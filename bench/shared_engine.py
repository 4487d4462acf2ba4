"""What the in-process benches share: the engine (the default model, cache reused, with the
three built-in vectors, trained into the bench's data dir unless already there), and a
scene's reset as the decision probes need it."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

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


def scene_reset(scene):
    """A ResetReply for ``scene`` (a SceneSpec) without the sim: its objects as the scene
    file describes them, for resolving a request's task and options (no physics)."""
    from schemas.sim import ResetReply, TableInfo, WorkspaceGrid

    return ResetReply(scene=scene.name, seed=0, objects=[o.describe() for o in scene.objects],
                      listed=[], workspace=WorkspaceGrid(bounds_min=(0, 0, 0), bounds_max=(1, 1, 1)),
                      table=TableInfo(top_z=0, footprint_min=(0, 0), footprint_max=(1, 1)),
                      robot_base=(0, 0, 0), gripper_max_opening=0.08, task=scene.task)
