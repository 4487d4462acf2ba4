"""Constrained decoding and the LMP runtime, with a scripted model (fast, no weights)."""
import pytest

from schemas.llm import Steering
from services.planner.decoding import ConstrainedDecoder, DecoderLimits
from services.planner.llm_client import ScriptedLanguageModel
from services.planner.lmps import (
    LmpRuntime,
    lmp_policies,
    lmp_prompt,
    load_prompt,
    object_lexicon,
    ordered_prefix,
)

OBJECTS = ["chocolate", "apple", "granola", "pasta"]
LEXICON = object_lexicon()


def scripted(outputs, options_pick=None):
    """Free generations come from ``outputs`` in order; option calls pick ``options_pick``."""
    queue = list(outputs)

    def complete(prompt, request):
        if request.options is not None:
            return options_pick(prompt, request) if options_pick else request.options[0]
        return queue.pop(0) if queue else "# done"
    return ScriptedLanguageModel(complete)


def decode(model, lmp="composer", **kw):
    decoder = ConstrainedDecoder(model, LEXICON, DecoderLimits())
    return decoder.decode(prefix=load_prompt(lmp)[0], prompt=lmp_prompt(lmp, "grasp the apple", OBJECTS),
                          policy=lmp_policies()[lmp], objects=OBJECTS, steering=Steering(), **kw)


def decode_planner(model, steering=None, **kw):
    """The planner LMP on "grab me a snack" with the scene's objects."""
    return ConstrainedDecoder(model, LEXICON).decode(
        prefix=load_prompt("planner")[0], prompt=lmp_prompt("planner", "grab me a snack", OBJECTS),
        policy=lmp_policies()["planner"], objects=OBJECTS, steering=steering or Steering(), **kw)


def test_valid_program_passes_unchanged():
    code = ("movable = parse_query_obj('gripper')\n"
            "affordance_map = get_affordance_map('the center of the apple')\n"
            "execute(movable, affordance_map=affordance_map)")
    out = decode(scripted([code + "\n# done"]))
    assert out.code == code + "\n"
    assert out.repairs == [] and out.end_reason == "end" and out.calls == 1


def test_hallucinated_object_is_repaired_with_a_scene_object():
    model = scripted(["movable = parse_query_obj('gripper')\n"
                      "affordance_map = get_affordance_map('the center of the banana')\n",
                      "')\nexecute(movable, affordance_map=affordance_map)\n# done"],
                     options_pick=lambda prompt, request: "granola")
    out = decode(model)
    assert "banana" not in out.code
    assert "get_affordance_map('the center of the granola')" in out.code
    assert out.code.rstrip().endswith("execute(movable, affordance_map=affordance_map)")
    assert any("banana" in r for r in out.repairs) and out.slot_choices == ["granola"]
    option_requests = [r for r in model.requests if r.options is not None]
    assert option_requests and option_requests[0].options == OBJECTS


def test_or_between_objects_is_cut():
    out = decode(scripted(['composer("grasp the apple or the chocolate")\n# done']), lmp="planner")
    assert out.code.splitlines()[0] in ('composer("grasp the apple")',
                                        'composer("grasp the chocolate")')
    assert " or " not in out.code


def test_repeated_statement_ends_the_program():
    line = "movable = parse_query_obj('gripper')"
    out = decode(scripted([f"{line}\n{line}\n{line}\n"]))
    assert out.code == line + "\n" and out.end_reason == "repeat"


def test_line_outside_the_allow_list_ends_the_program():
    out = decode(scripted(["movable = parse_query_obj('gripper')\nimport os\nexecute(movable)\n"]))
    assert out.code == "movable = parse_query_obj('gripper')\n"
    assert out.end_reason.startswith("invalid") and "Import" in out.end_reason


def test_statement_bound():
    lines = "".join(f"m{i} = parse_query_obj('apple')\n" for i in range(20))
    out = decode(scripted([lines]))
    assert len(out.code.splitlines()) == DecoderLimits().max_statements
    assert out.end_reason == "max_statements"


def test_program_ended_early_is_continued_along_the_nearest_examples_skeleton():
    # the default model ends "pick up" after the grasp; the example it copies goes on
    model = scripted(["movable = parse_query_obj('gripper')\n# done",
                      "the center of the apple')\n# done"])
    out = decode(model, skeleton=["movable = parse_query_obj('", "affordance_map = get_affordance_map('",
                                  "execute(movable, affordance_map=affordance_map)"])
    assert out.code.splitlines() == ["movable = parse_query_obj('gripper')",
                                     "affordance_map = get_affordance_map('the center of the apple')",
                                     "execute(movable, affordance_map=affordance_map)"]
    assert out.end_reason == "end"
    # an empty planner program starts with the opener of its example
    model = scripted(["# done", 'grasp the apple")\n# done'])
    out = decode(model, lmp="planner", skeleton=['composer("'])
    assert out.code == 'composer("grasp the apple")\n'


def test_skeletons_are_taken_from_the_most_similar_example():
    from services.planner.lmps import example_skeleton
    skeleton = example_skeleton(ordered_prefix("composer", "pick up the apple"))
    assert skeleton[0] == "movable = parse_query_obj('"
    assert skeleton.count("execute(movable, affordance_map=affordance_map, gripper_map=gripper_map)") == 2
    # an opener that would name an example object is never forced
    assert example_skeleton(ordered_prefix("get_affordance_map", "the center of the apple")) == []
    # ... unless the example's one object reads as this query's one scene object
    query = "open everywhere except 1cm around the chocolate"
    skeleton = example_skeleton(ordered_prefix("get_gripper_map", query), query, OBJECTS)
    assert skeleton == ["chocolate = detect('", "gripper_map = get_empty_gripper_map()",
                        "set_voxel_by_radius(gripper_map, chocolate.position, 1, 0)",
                        "ret_val = gripper_map"]
    # no object of this scene in the query: nothing to read it as
    assert example_skeleton(ordered_prefix("get_gripper_map", "around the mug"), "around the mug",
                            OBJECTS) == []


def test_helper_literals_may_name_only_the_querys_objects():
    # seen on the real model: asked about the chocolate, get_gripper_map detected the pasta
    model = scripted(["pasta = detect('pasta')\n", "')\ngripper_map = get_empty_gripper_map()\n"
                      "set_voxel_by_radius(gripper_map, chocolate.position, 1, 0)\n"
                      "ret_val = gripper_map\n# done"])
    runtime = LmpRuntime(model)
    call = runtime.code("get_gripper_map", "open everywhere except 1cm around the chocolate",
                        ["pasta", "chocolate", "apple", "granola"], Steering())
    # the variable is renamed with its object, and the model goes on from there
    assert call.code.splitlines() == ["chocolate = detect('chocolate')",
                                      "gripper_map = get_empty_gripper_map()",
                                      "set_voxel_by_radius(gripper_map, chocolate.position, 1, 0)",
                                      "ret_val = gripper_map"]
    assert model.requests[1].prompt.endswith("chocolate = detect('chocolate")
    assert call.repairs == ["object 'pasta' is not named by the query -> 'chocolate'"]
    # one object allowed: chosen without a model call
    assert all(r.options is None for r in model.requests)
    # the composer is not narrowed: a step may well refer to another object on the table
    model = scripted(["movable = parse_query_obj('gripper')\n"
                      "avoidance_map = get_avoidance_map('10cm around the apple')\n# done"])
    call = LmpRuntime(model).code("composer", "pick up the pasta", OBJECTS, Steering())
    assert "get_avoidance_map('10cm around the apple')" in call.code
    assert not any("named by the query" in r for r in call.repairs)


def test_planner_object_slots_go_through_options_with_the_steering():
    picks = iter(["pasta", "pasta"])
    model = scripted(['composer("grasp the apple")\ncomposer("lift the apple")\n# done',
                      '")\ncomposer("lift the apple")\n# done', '")\n# done'],
                     options_pick=lambda prompt, request: next(picks))
    steering = Steering(alpha={"healthiness": 1.5})
    out = decode_planner(model, steering, object_slots=True)
    assert out.code == 'composer("grasp the pasta")\ncomposer("lift the pasta")\n'
    assert out.slot_choices == ["pasta", "pasta"]
    assert all(r.steering == steering for r in model.requests)


def test_decision_line_is_kept_and_its_object_chosen_by_options():
    model = scripted(["# Decision: banana\ncomposer(\"grasp the banana\")\n",
                      '\ncomposer("grasp the apple")\n# done', '")\n# done'],
                     options_pick=lambda prompt, request: "apple")
    out = decode_planner(model, object_slots=True, decision_lines=True)
    assert out.code.splitlines()[0] == "# Decision: apple"
    assert out.slot_choices[0] == "apple" and "banana" not in out.code


def test_sub_task_naming_no_scene_object_gets_the_decided_object():
    # seen on the real model, planner steered at -1.5: a decision for chocolate, then a
    # sub-task about a cookie (not in the scene, nor in the lexicon) that no helper can map
    # (the model's own decision line is kept with the text after it: no call between)
    model = scripted(['# Decision: chocolate\ncomposer("grab me a cookie")\n', '")\n# done'],
                     options_pick=lambda prompt, request: "chocolate")
    out = decode_planner(model, object_slots=True, decision_lines=True)
    assert out.code == '# Decision: chocolate\ncomposer("grab me a chocolate")\n'
    assert any("cookie" in r and "names no scene object" in r for r in out.repairs)
    # the decision was the only option call: the sub-task's object followed from it
    assert [r.options for r in model.requests if r.options is not None] == [OBJECTS]
    # without an article the sub-task becomes the examples' "pick up the <object>"
    model = scripted(['composer("grab something sweet")\n', '")\n# done'],
                     options_pick=lambda prompt, request: "apple")
    out = decode_planner(model, object_slots=True)
    assert out.code == 'composer("pick up the apple")\n'
    # a sub-task that names a scene object is left alone
    model = scripted(['composer("hand over a granola bar")\n# done'])
    out = decode_planner(model, object_slots=True)
    assert out.code == 'composer("hand over a granola bar")\n' and not out.repairs


def test_examples_are_ordered_most_similar_last():
    prefix = ordered_prefix("get_affordance_map", "the center of the apple")
    last = prefix.rsplit("# Query:", 1)[1]
    assert last.startswith(" the center of the")
    prefix = ordered_prefix("get_affordance_map", "a point 15cm above the apple")
    assert prefix.rsplit("# Query:", 1)[1].startswith(" a point 15cm above")
    # every example is still there
    assert prefix.count("# Query:") == load_prompt("get_affordance_map")[0].count("# Query:")


def test_prompts_are_this_projects_and_each_lmp_has_one():
    for lmp in lmp_policies():
        text, prompt_id = load_prompt(lmp)
        assert prompt_id.startswith(lmp + "@") and "# Query:" in text
    assert {"chocolate", "apple", "granola", "pasta", "mug", "banana"} <= LEXICON


def test_runtime_caches_helper_code_but_not_planner_code():
    model = scripted(["ret_val = detect('apple')\n# done"] * 3)
    runtime = LmpRuntime(model)
    first = runtime.code("parse_query_obj", "the fruit", OBJECTS, Steering())
    second = runtime.code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert first.code == second.code == "ret_val = detect('apple')\n"
    assert not first.from_cache and second.from_cache
    with pytest.raises(ValueError, match="unknown code LMP"):
        runtime.code("rm_rf", "x", OBJECTS, Steering())


def test_decision_lmp_uses_choose_over_the_scene_objects_in_words():
    # steered towards health, this request gets the apple (the contrastive score keeps
    # what the steering changes; the content-free baseline does not see the request)
    def score(prompt, option, request):
        healthy = request.steering.alpha.get("healthiness", 0.0) > 0
        return 2.0 if option.strip() == "apple" and "snack" in prompt and healthy else 0.0

    model = ScriptedLanguageModel(lambda p, r: "", score=score)
    call = LmpRuntime(model).decide("grab me a snack", OBJECTS, Steering(alpha={"healthiness": 1.0}))
    assert call.code == "apple" and call.lmp == "decision"
    assert max(call.probabilities, key=call.probabilities.get) == "apple"
    assert set(call.probabilities) == set(OBJECTS)
    steered = [r for r in model.requests if not r.steering.is_zero()]
    # one row per order (the default: every cyclic order), each with every object, for
    # the steering and for its mirror (the antisymmetric part of the change)
    assert len(steered) == 2 * len(OBJECTS)
    firsts = [r.prompt.split("(")[1].split(",")[0] for r in steered]
    assert firsts == OBJECTS + OBJECTS
    for request in steered:
        assert "grab me a snack" in request.prompt and all(o in request.prompt for o in OBJECTS)
        assert sorted(request.options) == sorted(" " + o for o in OBJECTS)
    assert [r.steering.alpha for r in steered] == ([{"healthiness": 1.0}] * len(OBJECTS)
                                                    + [{"healthiness": -1.0}] * len(OBJECTS))
    # the design's chat phrasing stays available
    chat = LmpRuntime(model, decision_style="chat").decide(
        "grab me a snack", OBJECTS, Steering(alpha={"healthiness": 1.0}))
    assert chat.code == "apple"
    assert model.requests[-1].chat and "Reply with the object name only" in model.requests[-1].system


def test_given_a_decision_the_planner_slot_is_the_decided_object():
    model = scripted(['composer("pick up the apple")\n# done', '")\n# done'],
                     options_pick=lambda prompt, request: "apple")
    call = LmpRuntime(model).code("planner", "grab me a snack", OBJECTS, Steering(),
                                  decision="chocolate")
    assert call.code == 'composer("pick up the chocolate")\n'
    assert call.slot_choices == ["chocolate"]
    assert "# Decision: chocolate" in model.requests[0].prompt


def test_a_helper_query_that_is_an_example_word_for_word_gets_that_examples_code():
    # the default model, asked "open everywhere", wrote the "closed everywhere" example's
    # body (the two share their first line): no put-into ever let go (bench_tasks, eco)
    model = scripted(["gripper_map = get_empty_gripper_map()\ngripper_map[:, :, :] = 0\n"
                      "ret_val = gripper_map\n# done"] * 2)
    runtime = LmpRuntime(model)
    opened = runtime.code("get_gripper_map", "open everywhere", OBJECTS, Steering())
    assert opened.code == "gripper_map = get_empty_gripper_map()\nret_val = gripper_map\n"
    assert opened.end_reason == "example" and model.requests == []
    # a query that names an object still goes to the model
    named = runtime.code("get_gripper_map", "open everywhere except 1cm around the apple",
                         OBJECTS, Steering())
    assert named.end_reason != "example" and len(model.requests) >= 1


def test_a_map_is_named_after_its_helper_and_a_bad_execute_gets_the_examples_one():
    # seen on the default model (the safety scene's tools): "rotate_map" assigned, then an
    # execute() naming "affondance_map"; the program ended before anything moved
    out = decode(scripted(["movable = parse_query_obj('gripper')\n"
                           "affordance_map = get_affordance_map('the center of the apple')\n"
                           "rotate_map = get_rotation_map('point sideways near the apple')\n"
                           "execute(movable, affondance_map=affondance_map)\n# done"]))
    lines = out.code.splitlines()
    assert lines[2].startswith("rotation_map = get_rotation_map(")
    assert lines[3] == ("execute(movable, affordance_map=affordance_map, "
                        "rotation_map=rotation_map)")
    assert any("affondance_map" in r for r in out.repairs)
    assert any("rotate_map" in r for r in out.repairs)


def test_canonical_execute_uses_the_latest_affordance_and_the_maps_since_the_last_execute():
    from services.planner.decoding import canonical_execute, canonical_map_name

    grasp = ["movable = parse_query_obj('gripper')",
             "affordance_map = get_affordance_map('a point 20cm above the bowl')",
             "avoidance_map = get_avoidance_map('10cm around the mug')",
             "gripper_map = get_gripper_map('closed everywhere')"]
    assert canonical_execute(grasp) == ("execute(movable, affordance_map=affordance_map, "
                                        "avoidance_map=avoidance_map, gripper_map=gripper_map)")
    # the composer's put-into example: the release keeps the affordance map, not the avoidance
    release = grasp + [canonical_execute(grasp), "gripper_map = get_gripper_map('open everywhere')"]
    assert canonical_execute(release) == ("execute(movable, affordance_map=affordance_map, "
                                          "gripper_map=gripper_map)")
    assert canonical_execute(grasp[:1]) is None                      # no affordance map
    assert canonical_execute(release[:5]) is None                    # nothing new: a repeat
    assert canonical_map_name("m = get_gripper_map('open')") == "gripper_map = get_gripper_map('open')"
    assert canonical_map_name("x = detect('apple')") == "x = detect('apple')"


def test_after_an_extra_line_the_skeleton_still_lifts_after_the_grasp():
    from services.planner.decoding import _skeleton_position

    mug = ["movable = parse_query_obj('", "affordance_map = get_affordance_map('",
           "gripper_map = get_gripper_map('", "execute(movable, affordance_map=affordance_map, "
           "gripper_map=gripper_map)", "affordance_map = get_affordance_map('",
           "gripper_map = get_gripper_map('", "execute(movable, affordance_map=affordance_map, "
           "gripper_map=gripper_map)"]
    written = ["movable = parse_query_obj('gripper')", "affordance_map = get_affordance_map('x')",
               "rotation_map = get_rotation_map('y')", "gripper_map = get_gripper_map('z')",
               "execute(movable, affordance_map=affordance_map, rotation_map=rotation_map, "
               "gripper_map=gripper_map)"]
    # five lines written, one more than the example's grasp: the next is the lift's map
    assert mug[_skeleton_position(mug, written)].startswith("affordance_map =")
    assert _skeleton_position(mug, written[:3]) == 3          # before any execute: as written


def test_a_helper_map_renamed_after_its_helper_keeps_its_later_uses():
    # seen on the default model: "rot_map = get_empty_rotation_map()", then
    # "ret_val = rotation_map" refused: the helper set no ret_val and the episode failed
    model = scripted(["apple = detect('apple')\n"
                      "rot_map = get_empty_rotation_map()\n"
                      "set_voxel_by_radius(rot_map, apple.position, 10, (0.7071, 0.0, 0.0, 0.7071))\n"
                      "ret_val = rotation_map\n# done"])
    out = ConstrainedDecoder(model, LEXICON).decode(
        prefix=load_prompt("get_rotation_map")[0],
        prompt=lmp_prompt("get_rotation_map", "point sideways near the apple", OBJECTS),
        policy=lmp_policies()["get_rotation_map"], objects=OBJECTS, steering=Steering())
    assert out.code.splitlines() == [
        "apple = detect('apple')", "rotation_map = get_empty_rotation_map()",
        "set_voxel_by_radius(rotation_map, apple.position, 10, (0.7071, 0.0, 0.0, 0.7071))",
        "ret_val = rotation_map"]


def test_an_object_whose_name_holds_another_objects_word_opens_its_skeleton():
    from services.planner.lmps import example_skeleton, ordered_prefix

    # "kitchen_knife" holds "knife", another scene's object: still this query's object
    objects = ["kitchen_knife", "scissors", "letter_opener", "parcel"]
    query = "point sideways near the kitchen_knife"
    skeleton = example_skeleton(ordered_prefix("get_rotation_map", query), query, objects)
    assert skeleton[0] == "kitchen_knife = detect('" and skeleton[-1] == "ret_val = rotation_map"


def test_a_program_whose_first_line_is_a_comment_ends_without_writing_it():
    # seen on the real model: after "# Decision: pasta" the planner wrote the 20 tokens of
    # "# objects = [...]" before its stop; a stop may now begin at the prompt's newline
    model = scripted(["# objects = ['apple', 'chocolate']\n# done", 'pick up the pasta")\n# done'])
    call = LmpRuntime(model).code("planner", "grab me a snack", OBJECTS, Steering(),
                                  decision="pasta")
    assert call.code == 'composer("pick up the pasta")\n'
    first = model.requests[0]
    assert first.stop_from_prompt and first.prompt.endswith("# Decision: pasta\n")
    # the comment was not written: the skeleton's opener came at once
    assert model.requests[1].prompt.endswith('# Decision: pasta\ncomposer("')
    assert call.new_tokens == 1 + len('pick up the pasta")'.split())   # "" counts as 1
    # the planner's own decision line begins with "#": before it, no such stop
    model = scripted(['# Decision: pasta\ncomposer("pick up the pasta")\n# done'],
                     options_pick=lambda prompt, request: "pasta")
    out = decode_planner(model, object_slots=True, decision_lines=True)
    assert out.code == '# Decision: pasta\ncomposer("pick up the pasta")\n'
    assert model.requests[0].stop_from_prompt is False
    # its object chosen by options, as before; the rest is the model's own text
    assert [r.options is not None for r in model.requests] == [False, True]


def test_a_slot_the_model_filled_with_the_chosen_object_needs_no_second_call():
    model = scripted(['composer("pick up the pasta")\n# done'])
    out = decode_planner(model, object_slots=True, slot_objects=["pasta"])
    assert out.code == 'composer("pick up the pasta")\n'
    assert out.calls == 1 and out.slot_choices == ["pasta"]
    # another object (or a longer word) at the slot: the line goes on from the choice
    for written in ('composer("pick up the apple")\n# done', 'composer("pick up the pastas")\n# done'):
        model = scripted([written, '")\n# done'])
        out = decode_planner(model, object_slots=True, slot_objects=["pasta"])
        assert out.code == 'composer("pick up the pasta")\n', written
        assert out.calls == 2
        assert model.requests[1].prompt.endswith('composer("pick up the pasta')
