"""llm_steer stopped while it generates: the generation ends, the process exits cleanly.

Before issue 13 the request's thread was still inside torch when the interpreter exited,
and the process aborted with ``terminate called without an active exception``.
"""
from __future__ import annotations

import signal
import threading
import time

import pytest

from schemas.llm import KEY_GENERATE, GenerateReply, GenerateRequest
from spine.bus import Bus
from spine.errors import RequestFailed, Unavailable

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_sigint_during_a_generation_ends_it_and_exits_without_terminate(service, data_dir,
                                                                        model_cache_dir):
    client = Bus.open("test-client", durable=False)
    try:
        llm = service("services.llm_steer", alive="llm_steer", bus=client, timeout=240,
                      env={"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
                           "STEERPOSER_LLM_TRAIN_ON_START": "false"})
        outcome: dict = {}

        def ask() -> None:   # a long, greedy generation (counting does not stop by itself)
            try:
                outcome["reply"] = client.request(KEY_GENERATE, GenerateRequest(
                    prompt="Numbers: 1, 2, 3, 4, 5, 6, 7,", max_new_tokens=1024),
                    GenerateReply, timeout=120)
            except (RequestFailed, Unavailable, TimeoutError) as e:
                outcome["error"] = e

        asking = threading.Thread(target=ask)
        asking.start()
        time.sleep(2.0)                       # the model is generating
        assert "reply" not in outcome and "error" not in outcome, outcome
        llm.proc.send_signal(signal.SIGINT)
        started = time.monotonic()
        code = llm.proc.wait(30)
        stopped_in = time.monotonic() - started
        asking.join(30)
        out = llm.output()
        assert "terminate called" not in out, out[-2000:]
        assert code == 0 and stopped_in < 10, (code, stopped_in, out[-2000:])
        error = outcome.get("error")   # the generation was cut short, with a clean reply
        assert isinstance(error, RequestFailed) and error.code == "stopping", outcome
    finally:
        client.close()
