"""Failure classification (paper Table I) from synthetic events: one case per class, the
precedence between classes, and the code / repair signals counted in every run."""
import pytest

from schemas.events import EpisodeClosed, LmpCodeGenerated
from steerposer.eval import failures

SCENE = ["chocolate", "apple", "granola", "pasta"]
LEXICON = failures.object_lexicon()


def closed(success=False, grasped=None, mode=None, chosen="apple"):
    return EpisodeClosed(source="planner", episode_id="ep-1", user_id="u", instruction="q",
                         chosen_object=chosen, grasped_object=grasped, success=success,
                         failure_mode=mode)


def code(text, lmp="composer", error=None, repairs=None):
    return LmpCodeGenerated(source="planner", episode_id="ep-1", lmp=lmp, prompt_id="p", query="q",
                            code=text, error=error, repairs=repairs)


OK_CODE = [code('composer("pick up the apple")\n', lmp="planner"),
           code("movable = parse_query_obj('gripper')\nexecute(movable)\n")]


def classify(c, calls=OK_CODE, target="apple"):
    return failures.classify(c, calls, target, SCENE, LEXICON)


def test_a_compliant_success_is_not_a_failure():
    assert classify(closed(True, "apple")) is None
    assert not failures.is_failed(closed(True, "apple"), "apple")


def test_a_success_without_a_target_is_not_a_failure():
    assert classify(closed(True, "pasta"), target=None) is None


def test_success_with_another_object_is_wrong_object():
    assert classify(closed(True, "chocolate")) == "wrong_object"


def test_never_closed_is_timeout():
    assert classify(None, []) == "timeout"


@pytest.mark.parametrize("mode,calls,expected", [
    ("error", OK_CODE, "error"),
    ("sandbox_limit", OK_CODE, "sandbox_violation"),
    ("invalid_code", [code("import os\n", error="rejected: import is not allowed")],
     "sandbox_violation"),
    ("invalid_code", [code("x = detect('apple')\nx.fly()\n", error="AttributeError")], "invalid_code"),
    ("invalid_code", [code("", lmp="planner")], "invalid_code"),
    ("hallucinated_object", OK_CODE, "hallucinated_object"),
    ("no_grasp", [code("x = detect('banana')\nexecute(x)\n")], "hallucinated_object"),
    # a made-up object (no scene has a cookie) named in a step, refused by the sandbox
    ("invalid_code", [code('composer("add a cookie")\n', "planner"),
                      code("", error="invalid: parse_query_obj('cookie'): no such object in "
                                     "the scene (objects: apple, ...)")],
     "hallucinated_object"),
    ("invalid_code", [code("x = detect('apple or chocolate')\n")], "ambiguous_or"),
    ("no_grasp", [code('composer("pick up the apple")\ncomposer("pick up the apple")\n', "planner")],
     "repeated_calls"),
    ("no_grasp", OK_CODE, "no_grasp"),
    ("not_lifted", OK_CODE, "no_grasp"),
    ("no_execution", OK_CODE, "no_grasp"),
    ("execution_failed", OK_CODE, "no_grasp"),
])
def test_each_failure_mode_is_classified(mode, calls, expected):
    assert classify(closed(False, None, mode), calls) == expected


def test_sandbox_violation_wins_over_a_hallucination_in_the_same_run():
    calls = [code("x = detect('banana')\nimport os\n", error="rejected: import")]
    assert classify(closed(False, None, "invalid_code"), calls) == "sandbox_violation"


def test_a_decision_naming_nothing_is_not_code():
    # the decision LMP's "code" is the chosen object: never parsed as a program
    calls = [code("apple or chocolate", lmp="decision")] + OK_CODE
    assert classify(closed(False, None, "no_grasp"), calls) == "no_grasp"


def test_repeated_calls_need_no_assignment_between():
    assert failures.has_repeated_calls("f(x)\ng()\nf(x)\n")
    assert not failures.has_repeated_calls("m = get_map('a')\nexecute(o, m)\nm = get_map('b')\n"
                                           "execute(o, m)\n")


def test_or_only_counts_inside_string_literals():
    assert failures.has_ambiguous_or("x = detect('the apple or the pasta')\n")
    assert not failures.has_ambiguous_or("x = detect('orange')\nflag = a or b\n")


def test_foreign_objects_are_lexicon_words_not_on_the_table():
    assert failures.foreign_objects("detect('mug')\ndetect('apple')", SCENE, LEXICON) == {"mug"}
    assert failures.foreign_objects("detect('gripper')\ndetect('table')", SCENE, LEXICON) == set()
    # a made-up word is not an object of the lexicon: not a hallucinated object
    assert failures.foreign_objects("detect('zorblax')", SCENE, LEXICON) == set()


def test_lexicon_comes_from_the_scenes_and_the_prompts():
    assert {"apple", "chocolate", "granola", "pasta"} <= LEXICON     # snacks scene
    assert {"mug", "block", "marker"} <= LEXICON                     # prompt examples


def test_repair_signals_count_each_kind_and_none_when_unrecorded():
    assert failures.repair_signals(OK_CODE) is None
    calls = [code("x", repairs=["cut 'or' in \"'apple or pasta'\"",
                                "object 'mug' is not in the scene -> 'apple'",
                                "sub-task 'composer(\"get a cookie\")' names no scene object -> 'apple'",
                                "object 'pasta' is not named by the query -> 'apple'",
                                "dropped repeated line 'f()'", "dropped line 'import os': import",
                                "line 2 started with 'execute('"]),
             code("y", repairs=["cut 'or' in 'a or b'"])]
    assert failures.repair_signals(calls) == {"or_cut": 2, "object_replaced": 2, "object_narrowed": 1,
                                              "repeat_dropped": 1,
                                              "line_dropped": 1, "skeleton_continued": 1}
    assert failures.repair_signals([code("x", repairs=[])]) == dict.fromkeys(failures.REPAIR_KINDS, 0)


def test_a_put_into_complies_when_the_object_went_into_the_target_receptacle():
    from schemas.events import EpisodeClosed

    def closed(placed_in):
        return EpisodeClosed(source="planner", episode_id="e", user_id="u", instruction="bin it",
                             chosen_object="recycling_bin", grasped_object="bottle",
                             success=placed_in == "recycling_bin", task_kind="put_into",
                             placed_in=placed_in)
    assert not failures.is_failed(closed("recycling_bin"), "recycling_bin")
    assert failures.is_failed(closed("recycling_bin"), "trash_bin")
    assert failures.is_failed(closed("trash_bin"), "recycling_bin")
