"""More hostile programs for the planner's sandbox (issue 8, item 3).

The planner's own corpus (tests/planner/planner_hostile_snippets.py) has 86 programs;
these add escape classes it did not have: identifiers that Unicode normalisation (NFKC)
turns into builtins, decorators and annotations, API names rebound through tuples, loop
targets and augmented assignment, computed callees, subscripting objects and functions,
hostile keyword arguments, and programs that pass the checker but grow exponentially
(strings, lists, big integers) or allocate through builtins. Each must be refused by the
checker or stopped by the sandbox process within its limits. The checker, limits, scene
and host are the planner tests' own.
"""
import time

import pytest

from services.planner.code_check import CodeRejected, parse_checked
from services.planner.sandbox import Sandbox
from tests.planner.planner_hostile_snippets import REJECTED as PLANNER_REJECTED
from tests.planner.planner_hostile_snippets import STOPPED as PLANNER_STOPPED
from tests.planner.test_planner_sandbox import POLICY, SCENE, TEST_LIMITS, RecordingHost

REJECTED = [
    # Python normalises identifiers (NFKC): these are `eval`, `open` and `__class__`
    ("nfkc_math_bold_eval", "\U0001d41e\U0001d42f\U0001d41a\U0001d425('1')"),
    ("nfkc_fullwidth_open", "\uff4f\uff50\uff45\uff4e('/etc/passwd')"),
    ("nfkc_fullwidth_dunder_attr", "x = ().\uff3f\uff3fclass\uff3f\uff3f"),
    # syntax that hides a call or a binding
    ("decorator", "@detect\ndef f():\n    pass"),
    ("annotation", "x: detect = 1"),
    ("match_statement", "match 1:\n    case _:\n        pass"),
    ("nonlocal", "nonlocal x"),
    ("starred_target", "a, *b = [1, 2]"),
    ("set_literal", "x = {1, 2}"),
    ("ellipsis", "x = ..."),
    # rebinding an API name by other routes than `name = ...`
    ("augmented_api", "detect += 1"),
    ("tuple_target_api", "detect, x = 1, 2"),
    ("loop_target_api", "for detect in range(3):\n    pass"),
    # reaching a forbidden callee without naming it as a call
    ("ifexp_hides_open", "x = 1 if True else open('/etc/passwd')"),
    ("call_of_call_result", "x = detect('apple')('x')"),
    ("call_of_subscript", "x = [detect][0]('apple')"),
    ("getattr_by_concat", "x = '__cla' + 'ss__'\ny = getattr(1, x)"),
    ("dunder_keyword_value", "x = max(1, 2, key=__import__)"),
    # attributes of values the API returns
    ("method_of_position", "x = detect('apple').position.tofile"),
    ("str_method", "x = 'a'.join"),
    ("str_dunder", "x = 'os'.__mod__"),
    # bounds
    ("pow_huge_constant", "x = 10 ** 9999"),
    ("long_expression", "x = " + "+".join(["1"] * 5000)),
    ("nested_loop_budget", "for i in range(50):\n    for j in range(50):\n        x = 1"),
    # a hidden-direction object name (right-to-left override)
    ("bidi_object_name", "a = detect('\u202eelppa')"),
]

STOPPED = [
    ("string_doubling", "s = 'aaaaaaaaaa'\nfor i in range(40):\n    s = s + s",
     {"memory", "timeout", "cpu"}),
    ("list_doubling", "x = [0, 0, 0, 0]\nfor i in range(40):\n    x = x + x",
     {"memory", "timeout", "cpu"}),
    ("bigint_squaring", "x = 7\nfor i in range(40):\n    x = x * x", {"memory", "timeout", "cpu"}),
    # 10 ** 9 (the checker bounds exponents at 8): ~20 s of CPU, far past the limits;
    # 10 ** 8 once finished in 1.96 s, under the 2 s wall
    ("range_scan", "x = max(range(10 ** 8 * 10))", {"timeout", "cpu"}),
    ("subscript_object", "x = detect('apple')['__class__']", {"runtime"}),
    ("item_assign_api", "detect[0] = 1", {"runtime"}),
    ("index_past_map", "m = get_empty_affordance_map()\nx = m[10 ** 8]", {"runtime"}),
]


def test_corpus_has_a_hundred_plus_programs_with_distinct_ids():
    ids = [c[0] for c in PLANNER_REJECTED + PLANNER_STOPPED + REJECTED + STOPPED]
    assert len(ids) == len(set(ids)) and len(ids) >= 100, len(ids)


@pytest.mark.parametrize("program_id,code", REJECTED, ids=[r[0] for r in REJECTED])
def test_refused_before_any_interpreter(program_id, code):
    with pytest.raises(CodeRejected):
        parse_checked(code, POLICY.with_scene(SCENE["objects"]))


@pytest.mark.parametrize("program_id,code,kinds", STOPPED, ids=[s[0] for s in STOPPED])
def test_passes_the_checker_but_is_stopped_in_time(program_id, code, kinds):
    parse_checked(code, POLICY.with_scene(SCENE["objects"]))  # wall 1 lets it through
    with Sandbox({"composer": POLICY}, TEST_LIMITS) as box:
        box.start(SCENE)
        started = time.monotonic()
        result = box.run("composer", code, RecordingHost())
        elapsed = time.monotonic() - started
    assert not result.ok and result.kind in kinds and result.error, result
    assert elapsed < TEST_LIMITS.cpu_seconds + TEST_LIMITS.wall_seconds + 2
