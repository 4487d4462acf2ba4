"""The planner's warm-up: the few-shot prefixes a first episode needs are computed in
llm_steer when the planner starts, on the real default model."""
from schemas.llm import GenerateRequest
from services.planner.lmps import WARM_CALLS, LmpRuntime, lmp_prompt


def test_warming_a_call_caches_the_prefix_a_later_call_of_another_object_is_sent_with(
        steer_engine):
    from services.planner.llm_client import EngineLanguageModel

    model = EngineLanguageModel(steer_engine)
    runtime = LmpRuntime(model)
    steer_engine.prefix_cache.clear()

    def cached_tokens(lmp: str, query: str, objects: list[str]) -> int:
        reply = model.generate(GenerateRequest(
            prefix=runtime.prefix_for(lmp, query), prompt=lmp_prompt(lmp, query, objects),
            max_new_tokens=1))
        return reply.generations[0].cached_tokens

    # cold: nothing of the composer's prefix is cached yet
    assert cached_tokens("composer", "pick up the granola", ["granola", "pasta"]) == 0
    steer_engine.prefix_cache.clear()
    for lmp, query in WARM_CALLS:
        runtime.warm_prefix(lmp, query)
    # what a first snacks episode asks, for another object than the warm-up's
    for lmp, query in [("planner", "bring me something to eat"),
                       ("composer", "pick up the granola"),
                       ("get_affordance_map", "the center of the granola"),
                       ("get_affordance_map", "a point 15cm above the granola"),
                       ("get_gripper_map", "open everywhere except 1cm around the granola")]:
        assert cached_tokens(lmp, query, ["granola", "pasta"]) > 100, (lmp, query)


def test_a_started_planner_warms_llm_steer_once_it_is_up(bus, service, model_cache_dir,
                                                        steer_engine, data_dir):
    import shutil
    import time

    shutil.copytree(steer_engine.vectors_dir, data_dir / "vectors")
    # the planner first: it waits for llm_steer, as under `steerposer up`
    planner = service("services.planner", env={"STEERPOSER_PLANNER_WARM_UP": "true"},
                      alive="planner", bus=bus, timeout=120)
    service("services.llm_steer", env={"STEERPOSER_LLM_MODEL_CACHE_DIR": str(model_cache_dir),
                                       "STEERPOSER_LLM_TRAIN_ON_START": "false"},
            alive="llm_steer", bus=bus, timeout=600)
    said = f"{len(WARM_CALLS)} of {len(WARM_CALLS)} few-shot prefixes computed in llm_steer"
    deadline = time.monotonic() + 180
    while said not in planner.output() and time.monotonic() < deadline:
        time.sleep(0.5)
    assert said in planner.output(), planner.output()[-3000:]


def test_decision_curves_do_not_push_the_code_prefixes_out_of_the_cache(steer_engine):
    """A curve goes to llm_steer in pieces of a dozen rows, each a prefix state of rows
    steered apart; those are kept apart from the code LMPs' prefixes, so the next new
    request still finds its examples computed."""
    import dataclasses

    from services.planner.llm_client import EngineLanguageModel
    from services.planner.service import CURVE_ROWS_PER_REQUEST

    model = EngineLanguageModel(steer_engine)
    runtime = LmpRuntime(model)
    steer_engine.prefix_cache.clear()
    for lmp, query in WARM_CALLS:
        runtime.warm_prefix(lmp, query)
    scorer = dataclasses.replace(runtime.decision_scorer, max_rows=CURVE_ROWS_PER_REQUEST)
    alphas = [round(-2 + 0.25 * i, 2) for i in range(17)]
    for request in ("fetch me a treat", "I could eat something", "what is there to nibble"):
        scorer.curve(request, ["apple", "chocolate", "granola", "pasta"], "healthiness", alphas)
    assert len(steer_engine.prefix_cache.mixed) == steer_engine.settings.prefix_cache_mixed_entries
    reply = model.generate(GenerateRequest(
        prefix=runtime.prefix_for("composer", "pick up the pasta"),
        prompt=lmp_prompt("composer", "pick up the pasta", ["pasta"]), max_new_tokens=1))
    assert reply.generations[0].cached_tokens > 100
