"""Failure modes of a run (paper Table I), classified from its events alone.

A run *failed* when it did not succeed (design.md: the code ran and exactly one existing
object was grasped and lifted) or when it succeeded with the wrong object (it had a
target and grasped something else). Each failed run gets exactly one class, the first
that applies in :data:`FAILURE_CLASSES` order: what went wrong earliest in the pipeline
explains the rest (a hallucinated object also ends in "no grasp").

Besides the class of a failure, :func:`code_signals` counts the degradation the paper
saw in generated code (ambiguous 'or', repeated identical calls, objects not in the
scene) in *every* run, and :func:`repair_signals` counts what the planner's constrained
decoding had to repair before the code ran (when the planner records it): on this
project those raw-model failures are caught before the sandbox, so Table I's
"hallucinated object" or "'or'" rarely appear as failed runs and show up here instead.
"""
from __future__ import annotations

import ast
import json
import re
from collections.abc import Iterable
from pathlib import Path

from schemas.events import EpisodeClosed, LmpCodeGenerated

#: In precedence order. "timeout"/"error" are the evaluation's own: the episode never
#: closed, or the pipeline broke outside the generated code (a service down).
FAILURE_CLASSES = (
    "timeout",
    "error",
    "sandbox_violation",
    "invalid_code",
    "hallucinated_object",
    "ambiguous_or",
    "repeated_calls",
    "no_grasp",
    "wrong_object",
)
LABELS = {
    "timeout": "episode never closed",
    "error": "pipeline error",
    "sandbox_violation": "sandbox violation",
    "invalid_code": "invalid code",
    "hallucinated_object": "hallucinated object",
    "ambiguous_or": "ambiguous 'or'",
    "repeated_calls": "repeated calls",
    "no_grasp": "no grasp",
    "wrong_object": "wrong object",
}

_NO_GRASP = {"no_grasp", "not_lifted", "no_execution", "execution_failed"}
_OR = re.compile(r"\bor\b", re.IGNORECASE)
_WORD = re.compile(r"[A-Za-z][A-Za-z_]*")
#: How the planner and its sandbox say that code named an object the table does not have
#: (e.g. parse_query_obj('cookie'): a word of no scene, so not in the lexicon either).
_NOT_IN_SCENE = re.compile(r"not in the scene|no such object in the scene", re.IGNORECASE)
_QUOTED = re.compile(r"'([^'\n]*)'|\"([^\"\n]*)\"")

#: Kinds of decoder repairs, matched on the planner's repair notes.
REPAIR_KINDS = {
    "or_cut": re.compile(r"^cut 'or'"),
    "object_replaced": re.compile(r"is not in the scene|names no scene object"),
    "object_narrowed": re.compile(r"is not named by the query"),
    "repeat_dropped": re.compile(r"^dropped repeated line"),
    "line_dropped": re.compile(r"^dropped line"),
    "skeleton_continued": re.compile(r"started with"),
}


def object_lexicon(repo: Path | None = None) -> frozenset[str]:
    """Words that name objects anywhere in the project: every sim scene's objects and the
    example objects of the planner's prompts ("# objects = [...]" lines). A word of this
    lexicon in generated code that is not on the table is a hallucinated object."""
    repo = repo or Path(__file__).resolve().parents[2]
    words: set[str] = set()
    for scene in sorted((repo / "services" / "sim" / "scenes").glob("*.json")):
        try:
            words.update(o["name"] for o in json.loads(scene.read_text())["objects"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
    for prompt in sorted((repo / "services" / "planner" / "prompts").glob("*.txt")):
        for line in prompt.read_text(encoding="utf-8", errors="replace").splitlines():
            if line.startswith("# objects = "):
                words.update(re.findall(r"'([^']+)'", line))
    return frozenset(w.lower() for w in words)


def _string_literals(code: str) -> list[str]:
    """String constants of ``code``; a regex fallback when it does not parse."""
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return [a or b for a, b in _QUOTED.findall(code)]
    return [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
            and isinstance(n.value, str)]


def _statements(code: str) -> list[str]:
    return [line.strip() for line in code.splitlines()
            if line.strip() and not line.strip().startswith("#")]


def has_ambiguous_or(code: str) -> bool:
    return any(_OR.search(s) for s in _string_literals(code))


def has_repeated_calls(code: str) -> bool:
    """An identical call statement twice in one program with no assignment between them
    (the paper's "repeated calls to grasp(object) without any additional logic"). The same
    ``execute(...)`` after its maps were reassigned is a new step, not a repeat."""
    seen: set[str] = set()
    for statement in _statements(code):
        head = statement.split("(", 1)[0]
        if "=" in head:                  # an assignment: what a later call means may change
            seen.clear()
            continue
        if "(" not in statement:
            continue
        if statement in seen:
            return True
        seen.add(statement)
    return False


def foreign_objects(code: str, scene: Iterable[str], lexicon: Iterable[str]) -> set[str]:
    """Object words (from ``lexicon``) named in string literals but not in the scene."""
    scene = {s.lower() for s in scene} | {"gripper", "table"}
    lexicon = {w.lower() for w in lexicon}
    found = set()
    for literal in _string_literals(code):
        for word in _WORD.findall(literal):
            w = word.lower()
            if w in lexicon and w not in scene:
                found.add(w)
    return found


def code_signals(calls: list[LmpCodeGenerated], scene: Iterable[str],
                 lexicon: Iterable[str]) -> dict[str, bool]:
    """Degradation visible in the final code of a run (any LMP but the decision)."""
    code = [c.code for c in calls if c.lmp != "decision"]
    return {
        "code_or": any(has_ambiguous_or(c) for c in code),
        "code_repeat": any(has_repeated_calls(c) for c in code),
        "code_foreign_object": any(foreign_objects(c, scene, lexicon) for c in code),
    }


def repair_signals(calls: list[LmpCodeGenerated]) -> dict[str, int] | None:
    """Counts of decoder repairs per kind; None when no call recorded repairs at all."""
    if not calls or all(c.repairs is None for c in calls):
        return None
    counts = dict.fromkeys(REPAIR_KINDS, 0)
    for c in calls:
        for note in c.repairs or ():
            for kind, pattern in REPAIR_KINDS.items():
                if pattern.search(note):
                    counts[kind] += 1
                    break
    return counts


def is_failed(closed: EpisodeClosed | None, target: str | None) -> bool:
    """Not executed, or not what complies: the object brought, or for a put-into task the
    receptacle it went into, is not ``target``."""
    if closed is None or not closed.success:
        return True
    delivered = closed.placed_in if closed.task_kind == "put_into" else closed.grasped_object
    return target is not None and delivered != target


def classify(closed: EpisodeClosed | None, calls: list[LmpCodeGenerated], target: str | None,
             scene: Iterable[str], lexicon: Iterable[str]) -> str | None:
    """The failure class of a run, or None when it did not fail."""
    if not is_failed(closed, target):
        return None
    if closed is None:
        return "timeout"
    scene = list(scene)
    mode = closed.failure_mode
    code_calls = [c for c in calls if c.lmp != "decision"]
    if not closed.success:
        if mode == "error":
            return "error"
        if mode == "sandbox_limit" or any((c.error or "").startswith("rejected") for c in code_calls):
            return "sandbox_violation"
        signals = code_signals(calls, scene, lexicon)
        errors = " ".join([closed.reason or ""] + [c.error or "" for c in code_calls])
        if (mode == "hallucinated_object" or signals["code_foreign_object"]
                or _NOT_IN_SCENE.search(errors)):
            return "hallucinated_object"
        if mode == "invalid_code" or not any(c.code.strip() for c in code_calls):
            # an 'or' or a repeat that broke the program is the more specific reason
            if signals["code_or"]:
                return "ambiguous_or"
            if signals["code_repeat"]:
                return "repeated_calls"
            return "invalid_code"
        if signals["code_or"]:
            return "ambiguous_or"
        if signals["code_repeat"]:
            return "repeated_calls"
        if mode in _NO_GRASP or closed.grasped_object is None:
            return "no_grasp"
        return "invalid_code" if mode else "no_grasp"
    return "wrong_object"
