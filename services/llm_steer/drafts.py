"""Prompt-lookup drafts: what the context (and a renamed copy of the prompt) proposes next.

Greedy decoding with lookup verifies a draft in one forward pass and keeps it up to the
model's first disagreement, so a draft decides how many passes a generation takes, never
what it writes on the float32 decoder (on the fast one, which pass computed a token can
flip a near-tie: the draft rule is part of ``SteerEngine.decoder_id``).

Few-shot LMP prompts are mostly renamings of their own examples: the query "the center of
the pasta." follows an example "the center of the mug." whose code, with ``pasta`` put
for ``mug``, is the answer. Plain lookup copies that code until the first name, then each
n-gram that holds "pasta" recurs nowhere and drafts break into 2-token pieces. So the
engine also searches a *renamed reference*: the prompt's few-shot part with every name
that a line of the request renames (``substitutions``) replaced by the request's name.
It depends on the prompt alone, so a prompt still decodes the same way every time.
"""
from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field

_WORD = re.compile(r"\w+")
#: Longest differing run of words (on either side) that counts as a renaming, and how
#: many such runs one line may have.
MAX_RENAMED_WORDS = 3
MAX_RENAMED_RUNS = 2
#: Words a renaming may not consist of: "pick up the apple" -> "pick up an apple" would
#: put "an" for every "the" of the examples.
FUNCTION_WORDS = frozenset(
    "a an the of to in on at by for with from into onto and or not is are be it this that"
    .split())
#: Longest n-gram looked up in the reference, and the longest draft taken from it: a
#: match of n tokens there proposes max(2, 2^(n-1)) of them, up to this many.
REFERENCE_NGRAM = 8
REFERENCE_TOKENS = 64


def _renamings(example: list[str], request: list[str]) -> tuple[int, list[tuple[str, str]]] | None:
    """(shared words, the runs of words in which two lines differ) if renaming those runs
    is all that differs ("put the marker into the cup" -> "put the bottle into the
    recycling bin": marker -> bottle, cup -> recycling bin); None otherwise (a word added
    or dropped, too little shared, a run longer than MAX_RENAMED_WORDS or more than
    MAX_RENAMED_RUNS of them, a run of function words only). Equal lines: (all, [])."""
    if example == request:
        return len(example), []
    ops = difflib.SequenceMatcher(None, example, request, autojunk=False).get_opcodes()
    runs = [(example[i1:i2], request[j1:j2]) for tag, i1, i2, j1, j2 in ops if tag != "equal"]
    if any(tag in ("insert", "delete") for tag, *_ in ops) or len(runs) > MAX_RENAMED_RUNS:
        return None
    if any(len(old) > MAX_RENAMED_WORDS or len(new) > MAX_RENAMED_WORDS
           or FUNCTION_WORDS.issuperset(old) or FUNCTION_WORDS.issuperset(new)
           for old, new in runs):
        return None
    shared = sum(i2 - i1 for tag, i1, i2, _, _ in ops if tag == "equal")
    # enough shared words that the lines say the same thing about different names
    if shared < (1 if max(len(example), len(request)) <= 3 else 2) or shared < len(runs):
        return None
    return shared, [(" ".join(old), " ".join(new)) for old, new in runs]


def substitutions(examples: str, request: str) -> dict[str, str]:
    """{old words: new words}: for each line of ``request``, the renamings of the example
    lines most like it (the most shared words; an equal line renames nothing), later
    request lines winning where two rename the same words. A pair of renamings that swap
    two names (a code line of the request that copies another example) is dropped."""
    example_lines = [w for line in examples.split("\n") if (w := _WORD.findall(line))]
    pairs: dict[str, str] = {}
    for line in request.split("\n"):
        words = _WORD.findall(line)
        if not words:
            continue
        found = [r for example in example_lines if (r := _renamings(example, words))]
        if not found:
            continue
        best = max(shared for shared, _ in found)
        for shared, runs in found:
            if shared == best:
                pairs.update(runs)
    return {old: new for old, new in pairs.items() if pairs.get(new) != old}


def apply_substitutions(text: str, pairs: dict[str, str]) -> str:
    """``text`` with each old run of words (whole words, any separators between them)
    replaced by its new one; the longest runs first."""
    if not pairs:
        return text
    olds = sorted(pairs, key=len, reverse=True)
    pattern = re.compile(r"\b(?:" + "|".join(r"\W+".join(map(re.escape, o.split(" ")))
                                              for o in olds) + r")\b")
    return pattern.sub(lambda m: pairs.get(" ".join(_WORD.findall(m.group(0))), m.group(0)),
                       text)


@dataclass
class Reference:
    """Token ids to draft from besides the context, indexed by token."""

    ids: list[int]
    pairs: dict[str, str] = field(default_factory=dict)
    #: token -> the positions where it occurs, followed by at least one token
    _ends: dict[int, list[int]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        for at, token in enumerate(self.ids[:-1]):
            self._ends.setdefault(token, []).append(at)

    def follow(self, tail: list[int], take: int) -> list[int]:
        """What followed the latest occurrence of ``tail``, up to ``take`` tokens."""
        n = len(tail)
        for end in reversed(self._ends.get(tail[-1], ())):
            if end + 1 >= n and self.ids[end + 1 - n:end + 1] == tail:
                return self.ids[end + 1:end + 1 + take]
        return []


def renamed_reference(examples: str, request: str, encode) -> Reference | None:
    """The reference for a prompt of ``examples`` (its few-shot part) then ``request``,
    or None where no request line renames an example line. ``encode``: text -> ids."""
    pairs = substitutions(examples, request)
    if not pairs:
        return None
    ids = list(encode(apply_substitutions(examples, pairs)))
    # a name of several words is one identifier in code: "the center of the recycling
    # bin" -> recycling_bin = detect('recycling_bin'); a second copy spells it so
    joined = {old: new.replace(" ", "_") for old, new in pairs.items()}
    if joined != pairs:
        ids += encode("\n" + apply_substitutions(examples, joined))
    return Reference(ids, pairs)


def _latest(context: list[int], tail: list[int], take: int, lo: int, hi: int) -> list[int]:
    """What followed the latest occurrence of ``tail`` starting in [lo, hi) before it."""
    n = len(tail)
    for start in range(min(hi, len(context) - n) - 1, lo - 1, -1):
        if context[start:start + n] == tail:
            follow = context[start + n:start + n + take]
            if follow:
                return follow
    return []


def lookup_draft(context: list[int], max_ngram: int, max_tokens: int, by_match: bool = False,
                 reference: Reference | None = None, split: int = 0,
                 budget: int | None = None) -> list[int]:
    """Tokens that followed the latest earlier occurrence of the context's last n-gram.

    Tries the longest n-gram first; [] when none recurs (or no budget is left). With
    ``by_match``, a match of n tokens proposes at most max(2, 2^(n-1)) of them (a pass
    of 3 tokens costs what one of 2 does, on either kernel). With a ``reference``, at each
    n the context after ``split`` (the request and the output so far) is searched first,
    then the reference (n-grams up to REFERENCE_NGRAM, drafts as long as their match, up
    to REFERENCE_TOKENS and ``budget``, the tokens left to write; default ``max_tokens``),
    then the context before ``split``; without one, this is the latest occurrence
    anywhere in the context.
    """
    budget = max_tokens if budget is None else budget
    if max_tokens <= 0 or budget <= 0:
        return []
    end = len(context)
    longest = max(max_ngram, REFERENCE_NGRAM if reference is not None else 0)
    split = min(split, end)
    for n in range(min(longest, end - 1), 0, -1):
        tail = context[end - n:]
        grown = max(2, 2 ** (n - 1))
        take = min(max_tokens, grown) if by_match else max_tokens
        if n <= max_ngram and (found := _latest(context, tail, take, split, end)):
            return found
        if reference is not None and (
                found := reference.follow(tail, min(budget, grown, REFERENCE_TOKENS))):
            return found
        if n <= max_ngram and (found := _latest(context, tail, take, 0, split)):
            return found
    return []
