"""``python -m services.llm_steer``: load the model, train missing built-in vectors, serve."""
from __future__ import annotations

import logging
import os
import sys

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from services.llm_steer.settings import LlmSteerSettings, omp_environment
    from spine.settings import CommonSettings, settings_or_exit

    # Before torch loads (seconds): a bad setting is told at once.
    common = settings_or_exit("llm_steer", CommonSettings)
    settings = settings_or_exit("llm_steer", LlmSteerSettings)
    omp_environment(settings)      # read once, when torch loads libgomp (below)
    from services.llm_steer.engine import SteerEngine
    from services.llm_steer.errors import LlmError
    from services.llm_steer.model_loading import ModelLoadError
    from services.llm_steer.service import SERVICE, LlmSteerService
    from spine.bus import Bus

    try:
        engine = SteerEngine(settings, common)
    except (ModelLoadError, LlmError, ValueError) as e:
        print(f"llm_steer: {e}", file=sys.stderr)
        return 1
    logging.getLogger("steerposer.llm_steer").info(
        "loaded %s in %.1fs: %d layers, hidden %d, steering layers %s",
        engine.lm.model_id, engine.lm.load_seconds, engine.lm.num_layers, engine.lm.hidden_size,
        engine.layers)
    bus = Bus.open(SERVICE, common)
    service = LlmSteerService(engine, bus)
    # Train before serving: a planner that finds llm_steer alive can then steer at once.
    service.train_missing_builtin()
    for concept, err in engine.vector_errors.items():
        logging.getLogger("steerposer.llm_steer").warning("vector %s not loaded: %s", concept, err)
    service.start()
    idle = []
    bus.run_forever(on_stop=lambda: idle.append(service.stop()))
    if idle and not idle[0]:
        # A request is still inside torch (a vector being trained): the interpreter's
        # teardown would abort under it ("terminate called without an active exception").
        # The bus is closed and nothing else is owed: leave without that teardown.
        logging.getLogger("steerposer.llm_steer").warning(
            "a request was still computing at stop; exiting without waiting for it")
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
