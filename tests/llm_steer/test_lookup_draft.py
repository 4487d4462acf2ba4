"""Prompt-lookup drafts (no model): what a recurring n-gram proposes, and how long."""
from types import SimpleNamespace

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
