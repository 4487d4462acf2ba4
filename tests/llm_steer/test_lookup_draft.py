"""Prompt-lookup drafts (no model): what a recurring n-gram proposes, and how long, and
what the examples renamed for the request add."""
from types import SimpleNamespace

from services.llm_steer.drafts import (
    Reference,
    apply_substitutions,
    renamed_reference,
    substitutions,
)
from services.llm_steer.engine import SteerEngine, _lookup_draft
from services.llm_steer.settings import LlmSteerSettings

#: "a b c d e" then "x a b c d e f g h i j k l m n o p q r" ... then "a b c d e" again
CONTEXT = [1, 2, 3, 4, 5, 9, 1, 2, 3, 4, 5] + list(range(20, 40)) + [7, 1, 2, 3, 4, 5]


def test_the_latest_occurrence_of_the_longest_recurring_ngram_proposes_what_followed():
    # the 5-gram 1..5 last occurred before 20, 21, ...
    assert _lookup_draft(CONTEXT, 5, 16) == list(range(20, 36))
    assert _lookup_draft(CONTEXT, 5, 3) == [20, 21, 22]
    assert _lookup_draft(CONTEXT, 5, 0) == []
    assert _lookup_draft([1, 2, 3], 5, 16) == []          # nothing recurs


def test_by_match_a_draft_is_as_long_as_its_match_allows():
    # a 5-gram match: up to 2^4 = 16 tokens
    assert _lookup_draft(CONTEXT, 5, 16, by_match=True) == list(range(20, 36))
    # only 1-grams recur (a lone token): two tokens (a 3-token pass costs a 2-token one)
    assert _lookup_draft([5, 8, 6, 7, 5], 5, 16, by_match=True) == [8, 6]
    assert _lookup_draft([5, 8, 6, 7, 5], 5, 1, by_match=True) == [8]     # the budget
    # a 2-gram: two; a 3-gram: four; capped by the budget as before
    assert _lookup_draft([1, 2, 8, 9, 10, 11, 12, 1, 2], 5, 16, by_match=True) == [8, 9]
    assert _lookup_draft([1, 2, 3, 8, 9, 10, 11, 12, 1, 2, 3], 5, 16, by_match=True) == \
        [8, 9, 10, 11]
    assert _lookup_draft([1, 2, 3, 8, 9, 10, 11, 12, 1, 2, 3], 5, 2, by_match=True) == [8, 9]


def test_auto_drafts_by_match_wherever_the_fast_decoder_serves():
    def by_match(mode, fast):
        engine = SimpleNamespace(settings=LlmSteerSettings(lookup_draft=mode), fast=fast)
        return SteerEngine.draft_by_match.fget(engine)

    int4_only, with_amx = SimpleNamespace(bf16_tokens=0), SimpleNamespace(bf16_tokens=6)
    assert by_match("auto", int4_only) is True
    assert by_match("auto", with_amx) is True       # bfloat16 passes cost more with tokens too
    assert by_match("auto", None) is False          # the float32 decoder
    assert by_match("fixed", int4_only) is False
    assert by_match("by_match", with_amx) is True


# ------------------------------------------------------------ the renamed examples
EXAMPLES = ("# Query: the center of the mug.\nmug = detect('mug')\nx, y, z = mug.position\n"
            "# done\n# Query: a point 15cm above the red block.\nblock = detect('red block')\n"
            "# done\n# objects = ['sponge', 'bowl', 'mug']\n")


def test_a_request_line_that_renames_an_example_line_gives_the_renaming():
    assert substitutions(EXAMPLES, "# Query: the center of the pasta.\n") == {"mug": "pasta"}
    # a run of up to three words on either side; the shared words fix where it is
    assert substitutions(EXAMPLES, "# Query: a point 15cm above the green pear.\n") == \
        {"red block": "green pear"}
    # two runs of one line (a put-into task names the object and the receptacle)
    assert substitutions(EXAMPLES, "# Query: the top of the pasta box.\n") == \
        {"center": "top", "mug": "pasta box"}
    # a word added or dropped, a run of four words, function words: no renaming
    assert substitutions(EXAMPLES, "# Query: the exact center of the mug.\n") == {}
    assert substitutions(EXAMPLES, "# Query: the center of the big blue pasta box.\n") == {}
    assert substitutions(EXAMPLES, "# Query: the center of a mug.\n") == {}
    assert substitutions(EXAMPLES, "# objects = ['chocolate', 'apple', 'granola', 'pasta']\n") == {}
    assert substitutions(EXAMPLES, "") == {}
    # a later line of the request wins where two rename the same words
    assert substitutions(EXAMPLES, "# Query: the center of the cup.\n# Query: the center of "
                                   "the jar.\n") == {"mug": "jar"}


def test_renaming_replaces_whole_words_only():
    assert apply_substitutions("mug = detect('mug'); smug mugs", {"mug": "pasta"}) == \
        "pasta = detect('pasta'); smug mugs"
    assert apply_substitutions("detect('red block') # red  block", {"red block": "pear"}) == \
        "detect('pear') # pear"
    assert apply_substitutions("nothing to do", {}) == "nothing to do"


def test_drafts_from_the_reference_carry_on_through_a_new_name():
    # context: examples [1 2 3 | 7 9 9 4] (7 = the example's name), then the request
    # [1 2 3 | 8] (8 = the new name); the reference is the examples with 7 -> 8
    examples, request = [1, 2, 3, 7, 9, 9, 4, 5], [1, 2, 3, 8]
    reference = Reference([1, 2, 3, 8, 9, 9, 4, 5])
    split = len(examples)
    context = examples + request
    # plain lookup: no n-gram ending in the new name 8 recurs
    assert _lookup_draft(context, 5, 16, by_match=True) == []
    # the reference knows what follows "1 2 3 8": 4 tokens for a 4-gram match, budget 16
    assert _lookup_draft(context, 5, 16, True, reference, split) == [9, 9, 4, 5]
    # its drafts may be longer than plain lookup's cap, never longer than the budget
    assert _lookup_draft(context, 5, 2, True, reference, split, budget=3) == [9, 9, 4]
    assert _lookup_draft(context, 5, 2, True, reference, split, budget=0) == []


def test_the_request_and_output_come_first_then_the_reference_then_the_examples():
    reference = Reference([5, 6, 30, 31])
    # "5 6" occurs in the output (after split 4: followed by 20) and in the examples
    # (followed by 10) and in the reference (followed by 30)
    context = [5, 6, 10, 11] + [0, 5, 6, 20, 21] + [5, 6]
    assert _lookup_draft(context, 5, 16, True, reference, 4) == [20, 21]
    context = [5, 6, 10, 11] + [0, 7, 5, 6]
    assert _lookup_draft(context, 5, 16, True, reference, 4) == [30, 31]
    assert _lookup_draft(context, 5, 16, True, None, 4) == [10, 11]


def test_no_renaming_no_reference():
    encode = lambda text: [ord(c) for c in text]   # noqa: E731 (a stand-in tokenizer)
    assert renamed_reference(EXAMPLES, "# Query: something else entirely\n", encode) is None
    ref = renamed_reference(EXAMPLES, "# Query: the center of the pasta.\n", encode)
    assert ref is not None and ref.pairs == {"mug": "pasta"}
    assert "".join(map(chr, ref.ids)).startswith("# Query: the center of the pasta.\npasta = ")


def test_a_name_of_several_words_is_also_drafted_as_one_identifier():
    encode = lambda text: [ord(c) for c in text]   # noqa: E731 (a stand-in tokenizer)
    ref = renamed_reference(EXAMPLES, "# Query: the center of the recycling bin.\n", encode)
    assert ref is not None and ref.pairs == {"mug": "recycling bin"}
    text = "".join(map(chr, ref.ids))
    assert "recycling bin = detect('recycling bin')" in text        # the words, as asked
    assert "recycling_bin = detect('recycling_bin')" in text        # the identifier


def test_only_the_example_lines_most_like_a_request_line_rename():
    examples = ("# Query: give me the cup.\ncomposer(\"pick up the cup\")\n"
                "# Query: give me the pen.\ncomposer(\"pick up the pen\")\n"
                "composer(\"drop it into the bowl\")\n")
    # the request's code line equals an example line: it renames nothing, although it
    # also renames "pick up the pen" and (two runs) "drop it into the bowl"
    request = "# Query: give me the fork.\ncomposer(\"pick up the cup\")\n"
    assert substitutions(examples, request) == {"cup": "fork", "pen": "fork"}
