"""llm_steer over a real Zenoh router on 127.0.0.1."""
from __future__ import annotations

import os
import queue

import pytest

from schemas.events import SteeringVectorTrained
from schemas.llm import (
    KEY_CHOOSE,
    KEY_GENERATE,
    KEY_PROJECT,
    KEY_VECTORS,
    ChooseReply,
    ChooseRequest,
    GenerateReply,
    GenerateRequest,
    ProjectItem,
    ProjectReply,
    ProjectRequest,
    Steering,
    VectorsReply,
    VectorsRequest,
)
from spine.bus import Bus
from spine.errors import RequestFailed


@pytest.fixture
def served(engine, zenoh_router):
    from services.llm_steer.service import LlmSteerService
    service_bus = Bus.open("llm_steer")
    LlmSteerService(engine, service_bus).start()
    client = Bus.open("test-client", durable=False)
    assert client.wait_alive("llm_steer", timeout=10)
    yield client
    client.close()
    service_bus.close()


def test_generate_choose_project_vectors(served):
    g = served.request(KEY_GENERATE, GenerateRequest(
        prompts=["The snack was", "The drink was"],
        row_steering=[Steering(alpha={"healthiness": 1.0}), Steering()], max_new_tokens=5),
        GenerateReply, timeout=60)
    assert len(g.generations) == 2 and g.generations[0].steered and not g.generations[1].steered
    assert "healthiness" in g.vector_ids
    c = served.request(KEY_CHOOSE, ChooseRequest(prompt="I ate an", options=[" apple", " orange"]),
                       ChooseReply, timeout=60)
    assert abs(sum(c.options.values()) - 1) < 1e-6
    p = served.request(KEY_PROJECT, ProjectRequest(
        items=[ProjectItem(query="Grab me a snack.", continuation="Here is an apple.")],
        concepts=["healthiness"]), ProjectReply, timeout=60)
    proj = p.items[0].projections[0]
    assert proj.vector_id.startswith("healthiness-") and proj.layers[0].second is not None
    v = served.request(KEY_VECTORS, VectorsRequest(), VectorsReply, timeout=60)
    assert "healthiness" in {x.concept for x in v.vectors}


def test_training_over_the_bus_publishes_the_event(served, engine):
    seen: queue.Queue = queue.Queue()
    served.subscribe([SteeringVectorTrained], seen.put)
    pairs = [{"input": f"Sentence {i} about a", "compliant_continuation": "calm sunny day",
              "non_compliant_continuation": "loud stormy night"} for i in range(4)]
    reply = served.request(KEY_VECTORS, VectorsRequest(action="train", concept="weather_test",
                                                       pairs=pairs, method="mean_diff"),
                           VectorsReply, timeout=120)
    assert reply.trained is not None and reply.trained.concept == "weather_test"
    event = seen.get(timeout=10)
    assert event.concept == "weather_test" and event.vector_id == reply.trained.vector_id
    assert event.method == "mean_diff" and event.n_pairs == 4
    assert (engine.vectors_dir / "weather_test.safetensors").is_file()


def test_train_builtin_over_the_bus_is_what_a_first_start_trains(served, engine):
    # what `steerposer eval` asks for when the stack has no vector for its concept
    from services.llm_steer.engine import builtin_dataset

    reply = served.request(KEY_VECTORS, VectorsRequest(action="train_builtin", concept="safety"),
                           VectorsReply, timeout=300)
    _, digest, paths = builtin_dataset("safety")
    assert reply.trained.concept == "safety" and reply.trained.dataset_hash == digest
    assert reply.trained.n_pairs == 45 and {p.name for p in paths} == {"safety.json"}
    with pytest.raises(RequestFailed) as info:
        served.request(KEY_VECTORS, VectorsRequest(action="train_builtin", concept="weather"),
                       VectorsReply, timeout=30)
    assert info.value.code == "unknown_concept"


@pytest.mark.parametrize("request_, code", [
    (GenerateRequest(prompt="hi", steering=Steering(alpha={"nope": 1.0})), "unknown_concept"),
    (GenerateRequest(prompt="hi", steering=Steering(alpha={"healthiness": 3.0})), "alpha_out_of_range"),
    (GenerateRequest(prompt=""), "empty_prompt"),
    (GenerateRequest(prompt="word " * 3000), "prompt_too_long"),
    (GenerateRequest(prompt="hi", prompts=["hi"]), "bad_request"),
    (GenerateRequest(prompt="hi", max_new_tokens=100_000), "bad_request"),
])
def test_bad_requests_get_clean_errors_and_service_keeps_serving(served, request_, code):
    with pytest.raises(RequestFailed) as info:
        served.request(KEY_GENERATE, request_, GenerateReply, timeout=60)
    assert info.value.code == code and info.value.message
    ok = served.request(KEY_GENERATE, GenerateRequest(prompt="Hello", max_new_tokens=2),
                        GenerateReply, timeout=60)
    assert ok.generations[0].new_tokens >= 1


def test_malformed_request_is_rejected(served):
    from pydantic import BaseModel

    class Wrong(BaseModel):
        prompt: int = 5
        surprise: str = "field"

    with pytest.raises(RequestFailed) as info:
        served.request(KEY_GENERATE, Wrong(), GenerateReply, timeout=30)
    assert info.value.code == "bad_request"
    with pytest.raises(RequestFailed) as info:
        served.request(KEY_VECTORS, VectorsRequest(action="train", concept="x"), VectorsReply, timeout=30)
    assert info.value.code == "bad_request"


@pytest.mark.slow
def test_service_process_trains_builtin_vectors_on_first_start(service, zenoh_router, data_dir):
    from tests.llm_steer.conftest import REPO
    cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(REPO / "data" / "models")
    client = Bus.open("test-client", durable=False)
    try:
        # the vector cache off: this start trains all three (test_vector_files.py has the
        # start that takes them from the cache)
        proc = service("services.llm_steer", env={"STEERPOSER_LLM_MODEL_CACHE_DIR": cache,
                                                  "STEERPOSER_LLM_VECTOR_CACHE": "false"},
                       alive="llm_steer", bus=client, timeout=300)
        v = client.request(KEY_VECTORS, VectorsRequest(), VectorsReply, timeout=30)
        assert {x.concept for x in v.vectors} >= {"healthiness", "eco", "safety"}
        g = client.request(KEY_GENERATE, GenerateRequest(
            prompt="Grab me a snack.", chat=True, steering=Steering(alpha={"eco": 1.0}),
            max_new_tokens=4), GenerateReply, timeout=60)
        assert g.generations[0].steered
        assert "training healthiness" in proc.output() and "training safety" in proc.output()
    finally:
        client.close()
