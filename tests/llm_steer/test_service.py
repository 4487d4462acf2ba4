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
def test_service_process_trains_builtin_vectors_on_first_start(service, zenoh_router, data_dir,
                                                               steer_engine):
    import shutil

    from tests.llm_steer.conftest import REPO
    cache = os.environ.get("STEERPOSER_LLM_MODEL_CACHE_DIR") or str(REPO / "data" / "models")
    # the data dir has the session's healthiness vector: the start trains the other two
    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    client = Bus.open("test-client", durable=False)
    try:
        # the vector cache off: this start trains what is missing (test_vector_files.py
        # has the start that takes it from the cache)
        proc = service("services.llm_steer", env={"STEERPOSER_LLM_MODEL_CACHE_DIR": cache,
                                                  "STEERPOSER_LLM_VECTOR_CACHE": "false"},
                       alive="llm_steer", bus=client, timeout=300)
        v = client.request(KEY_VECTORS, VectorsRequest(), VectorsReply, timeout=30)
        assert {x.concept for x in v.vectors} >= {"healthiness", "eco", "safety"}
        g = client.request(KEY_GENERATE, GenerateRequest(
            prompt="Grab me a snack.", chat=True, steering=Steering(alpha={"eco": 1.0}),
            max_new_tokens=4), GenerateReply, timeout=60)
        assert g.generations[0].steered
        out = proc.output()
        assert "training eco" in out and "training safety" in out, out[-2000:]
        assert "training healthiness" not in out
    finally:
        client.close()


def test_the_same_request_from_two_clients_at_once_is_computed_once(served, engine):
    """Two planners asking for the same code at the same moment: the model writes it once
    and both get it; the same request afterwards is computed again, and so is another."""
    import threading

    computed: list[list[str]] = []
    real = engine._generate_locked

    def counting(job):
        computed.append(job.prompts)
        return real(job)

    engine._generate_locked = counting
    try:
        request = GenerateRequest(prompt="composer('pick up the", max_new_tokens=12)
        clients = [Bus.open(f"planner-{k}", durable=False) for k in range(2)]
        replies: list = [None, None]
        ready = threading.Barrier(2)

        def ask(k: int) -> None:
            ready.wait()
            replies[k] = clients[k].request(KEY_GENERATE, request, GenerateReply, timeout=60)

        threads = [threading.Thread(target=ask, args=(k,)) for k in range(2)]
        try:
            # a slow request ahead makes both wait their turn together
            slow = threading.Thread(target=served.request, args=(KEY_GENERATE, GenerateRequest(
                prompt="The kitchen robot", max_new_tokens=48), GenerateReply), kwargs={
                "timeout": 60})
            slow.start()
            for t in threads:
                t.start()
            for t in (slow, *threads):
                t.join(60)
        finally:
            for c in clients:
                c.close()
        a, b = (r.generations[0] for r in replies)
        assert a.text == b.text and a.new_tokens == b.new_tokens
        assert sorted([a.shared, b.shared]) == [False, True]
        assert computed.count(["composer('pick up the"]) == 1, computed
        again = served.request(KEY_GENERATE, request, GenerateReply, timeout=60).generations[0]
        assert not again.shared and again.text == a.text
        assert computed.count(["composer('pick up the"]) == 2
        other = served.request(KEY_GENERATE, GenerateRequest(
            prompt="composer('pick up the", max_new_tokens=11), GenerateReply, timeout=60)
        assert not other.generations[0].shared and len(computed) == 4
    finally:
        engine._generate_locked = real


def test_status_says_what_serves_and_where_each_result_came_from(served, engine):
    from schemas.llm import (
        KEY_CHOOSE_BATCH,
        KEY_STATUS,
        ChooseBatchReply,
        ChooseBatchRequest,
        ChooseRow,
        LlmStatus,
        LlmStatusRequest,
    )

    before = served.request(KEY_STATUS, LlmStatusRequest(), LlmStatus, timeout=10)
    assert before.model_id == engine.lm.model_id and before.decoder == engine.decoder_id
    assert before.vectors["healthiness"] == engine.vectors["healthiness"].vector_id
    assert before.steering_layers == engine.layers and before.up_seconds > 0
    assert before.result_store is None          # the tests' engine keeps nothing on disk
    # a batch no other test asks: two new rows computed, then the same two from memory
    rows = [ChooseRow(prompt="The status test's robot brought the", options=[" pear", " cake"],
                      steering=Steering(alpha={"healthiness": a})) for a in (-0.75, 0.75)]
    for _ in range(2):
        served.request(KEY_CHOOSE_BATCH, ChooseBatchRequest(rows=rows), ChooseBatchReply,
                       timeout=60)
    after = served.request(KEY_STATUS, LlmStatusRequest(), LlmStatus, timeout=10)
    assert after.choice_rows.computed - before.choice_rows.computed == 2
    assert after.choice_rows.memory - before.choice_rows.memory == 2
    assert after.choice_rows.store == before.choice_rows.store == 0
    assert after.requests["choose_batch"] - before.requests.get("choose_batch", 0) == 2
    assert after.forward_passes > before.forward_passes
    # a bad request is answered with an error and counted; status still answers
    with pytest.raises(RequestFailed):
        served.request(KEY_CHOOSE_BATCH, ChooseBatchRequest(rows=[ChooseRow(
            prompt="x", options=[" a"], steering=Steering(alpha={"weather": 1.0}))]),
            ChooseBatchReply, timeout=30)
    last = served.request(KEY_STATUS, LlmStatusRequest(), LlmStatus, timeout=10)
    assert last.requests["choose_batch"] == after.requests["choose_batch"] + 1
