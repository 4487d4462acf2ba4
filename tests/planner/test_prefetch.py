"""The composer's helper programs written ahead of their call (LmpRuntime.prefetch)."""
from __future__ import annotations

import itertools
import threading

from schemas.llm import Steering
from services.planner.llm_client import ScriptedLanguageModel
from services.planner.lmps import LmpRuntime, helper_calls

OBJECTS = ["chocolate", "apple", "granola", "pasta"]
COMPOSER_CODE = (
    "movable = parse_query_obj('gripper')\n"
    "affordance_map = get_affordance_map('the center of the apple')\n"
    "gripper_map = get_gripper_map('open everywhere except 1cm around the apple')\n"
    "execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)\n"
    "affordance_map = get_affordance_map('a point 10cm above the apple')\n"
    "execute(movable, affordance_map=affordance_map)\n")
HELPERS = [("get_affordance_map", "the center of the apple"),
           ("get_gripper_map", "open everywhere except 1cm around the apple"),
           ("get_affordance_map", "a point 10cm above the apple")]


def map_program(prompt: str) -> str:
    """A helper's program that names its query (so each call's code differs)."""
    query = prompt.rsplit("# Query: ", 1)[-1].split("\n", 1)[0].strip().rstrip(".")
    return f"apple = detect('apple')\nret_val = get_empty_affordance_map()  # {query}\n# done"


def recording_model(fail_first: set[str] | None = None):
    """A scripted model that records which thread asked for which query; a query in
    ``fail_first`` fails the first time it is asked."""
    asked: list[tuple[str, str]] = []
    failing = set(fail_first or ())

    def complete(prompt: str, request) -> str:
        query = prompt.rsplit("# Query: ", 1)[-1].split("\n", 1)[0].strip().rstrip(".")
        asked.append((threading.current_thread().name, query))
        if query in failing:
            failing.discard(query)
            raise ConnectionError("llm_steer went away")
        return map_program(prompt)
    return ScriptedLanguageModel(complete), asked


def calls_of(asked: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """(thread, query) per LMP call: a call may send the model several requests in a row."""
    return [key for key, _ in itertools.groupby(asked)]


def test_helper_calls_are_the_literal_map_queries_in_source_order():
    assert helper_calls(COMPOSER_CODE) == HELPERS
    # not a literal, not a map helper, or not code at all: nothing to write ahead
    assert helper_calls("q = 'the apple'\nm = get_affordance_map(q)\n"
                        "m2 = get_affordance_map(f'above {q}')\n") == []
    assert helper_calls("movable = parse_query_obj('gripper')\ncomposer('pick up the apple')\n") == []
    assert helper_calls("get_affordance_map('the apple'") == []


def test_a_prefetched_call_is_what_the_call_would_write_and_is_asked_once():
    plain_model, _ = recording_model()
    plain = LmpRuntime(plain_model)
    expected = [plain.code(lmp, q, OBJECTS, Steering()).code for lmp, q in HELPERS]
    assert len(set(expected)) == 3 and all(expected)

    model, asked = recording_model()
    runtime = LmpRuntime(model, prefetch=True)
    assert runtime.prefetch(COMPOSER_CODE, OBJECTS, lambda lmp: Steering()) == 3
    calls = [runtime.code(lmp, q, OBJECTS, Steering()) for lmp, q in HELPERS]
    assert [c.code for c in calls] == expected
    # reported as written (tokens, no cache hit): the episode's events stay the same
    assert [c.from_cache for c in calls] == [False, False, False]
    assert all(c.new_tokens > 0 for c in calls)
    # each query went to the model once, from the prefetch thread, in program order
    assert [q for _, q in calls_of(asked)] == [q for _, q in HELPERS]
    assert all(name.startswith("lmp-prefetch") for name, _ in asked)
    # asked again: the cache, as without prefetching
    again = runtime.code(*HELPERS[0], OBJECTS, Steering())
    assert again.from_cache and again.code == expected[0]
    # already known: not written again
    assert runtime.prefetch(COMPOSER_CODE, OBJECTS, lambda lmp: Steering()) == 0


def test_a_failed_prefetch_leaves_the_call_to_write_it_itself():
    model, asked = recording_model(fail_first={"the center of the apple"})
    runtime = LmpRuntime(model, prefetch=True, lmp_cache=False)
    runtime.prefetch(COMPOSER_CODE, OBJECTS, lambda lmp: Steering())
    call = runtime.code(*HELPERS[0], OBJECTS, Steering())
    assert "the center of the apple" in call.code
    # once by the prefetch (failed), once by the call itself (on this thread)
    tries = [name for name, q in calls_of(asked) if q == "the center of the apple"]
    assert len(tries) == 2 and tries[0].startswith("lmp-prefetch")
    assert tries[1] == threading.current_thread().name


def test_steering_is_part_of_what_is_prefetched():
    model, asked = recording_model()
    runtime = LmpRuntime(model, prefetch=True, lmp_cache=False)
    steered = Steering(alpha={"healthiness": 1.0})
    runtime.prefetch(COMPOSER_CODE, OBJECTS, lambda lmp: steered)
    me = threading.current_thread().name
    # an unsteered call is another call: this thread asks the model for it
    runtime.code(*HELPERS[0], OBJECTS, Steering())
    assert (me, HELPERS[0][1]) in calls_of(asked)
    # the steered one was written ahead, with its steering
    steered_call = runtime.code(*HELPERS[1], OBJECTS, steered)
    assert steered_call.steering == {"healthiness": 1.0}
    assert (me, HELPERS[1][1]) not in calls_of(asked)
    assert all(r.steering == steered for r in model.requests
               if "open everywhere" in (r.prompt or ""))
    runtime.drop_prefetches()      # the episode ends: the rest is not waited for
    runtime.code(*HELPERS[2], OBJECTS, steered)
    assert calls_of(asked)[-1][1] == HELPERS[2][1]


def test_prefetch_off_writes_nothing_ahead():
    model, asked = recording_model()
    runtime = LmpRuntime(model)
    assert runtime.prefetch(COMPOSER_CODE, OBJECTS, lambda lmp: Steering()) == 0
    assert asked == []
