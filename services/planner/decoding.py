"""Constrained decoding of LMP code on a small model, with llm_steer's primitives only.

The paper's 7B model needed regex clean-up and still failed at strong steering by
hallucinating objects, writing 'or' between objects and repeating calls (Table I). The
default model here has 135M parameters, so the decoder does not hope: it constrains.

llm_steer's token-level logits-processor hook lives inside its process and cannot cross
the bus, so the constraints are built from what a ``generate`` request carries — stop
sequences and ``options`` (output forced to one of a list of strings by a token trie):

- **bounded output**: stop sequences end the program at the model's own end marker
  (a comment or blank line), ``max_new_tokens`` bounds each call, and at most
  ``max_statements`` statements are kept.
- **object names only from the scene**: every string literal is scanned; a word that names
  a known object (the prompts' and scenes' object lexicon) that is not in this scene is
  cut off and the model picks again with ``options`` = the scene's objects, under the
  same steering; decoding then continues after the repaired name. A value-map helper
  whose query names scene objects may name only those.
- **no 'or' between objects**: the word "or" in a string literal ends the string there.
- **object slots** (optional, the planner's ``composer("... the <object>")``): the object
  is always chosen through ``options``, so steering the planner acts on a choice among the
  scene's objects and never on spelling. A sub-task that names no scene object at all
  ("grab me a cookie": a word outside the lexicon) gets its object the same way, after
  its last article (or as "pick up the <object>" when it has none).
- **only API functions, only the allowed subset**: each line is checked with the sandbox's
  allow-list checker as it arrives; the program ends before the first line that fails
  (the rest is never run), and before a statement that repeats an earlier one.

Every repair is recorded (:attr:`Decoded.repairs`) so the episode's events show what the
model wrote and what the constraint changed.
"""
from __future__ import annotations

import re
import time
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field

from schemas.llm import GenerateRequest, Steering
from services.planner.code_check import CheckPolicy, CodeRejected, parse_checked
from services.planner.llm_client import LanguageModel

_STRING = re.compile(r"(['\"])(.*?)\1")
_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_PLANNER_SLOT = re.compile(r'composer\(["\'][^"\']*?\bthe ')
_COMPOSER_TASK = re.compile(r'composer\((["\'])(.*?)\1')
_ARTICLE = re.compile(r"\b(?:the|a|an)\s+", re.IGNORECASE)
DECISION_LINE = "# Decision: "
#: Stop sequences: the few-shot prompts end every program with "# done". A blank line is
#: not an end: the default model sometimes separates two execute() groups with one.
PROGRAM_STOPS = ["\n#"]


_ASSIGNMENT = re.compile(r"^\s*[A-Za-z_][\w, \[\]:]*=[^=]")
#: ``<name> = get_<kind>_map(``: a value map, assigned (every example names it after its
#: helper: ``rotation_map = get_rotation_map(...)``)
_MAP_ASSIGNMENT = re.compile(r"^(\s*)([A-Za-z_]\w*)(\s*=\s*get_(?:empty_)?)(\w+_map)\(")
#: the keyword order of a canonical execute(): the examples' order
_MAP_KINDS = ("affordance_map", "avoidance_map", "rotation_map", "velocity_map", "gripper_map")


def canonical_map_name(line: str) -> str:
    """``rotate_map = get_rotation_map(...)`` -> ``rotation_map = get_rotation_map(...)``
    (and ``rot_map = get_empty_rotation_map()`` in a helper): a map variable named as
    its helper, so the lines that follow can name it (seen on the default model, the
    safety scene's tools: ``rotate_map`` assigned, then an execute() the checker had to
    refuse, and the tool was never picked up)."""
    m = _MAP_ASSIGNMENT.match(line)
    if m is None or m.group(2) == m.group(4) or m.group(4) not in _MAP_KINDS:
        return line
    return f"{m.group(1)}{m.group(4)}{m.group(3)}{m.group(4)}(" + line[m.end():]


_EXECUTE_KEYWORD = re.compile(r"(\w+)\s*=\s*(\w+)")


def odd_execute(line: str) -> bool:
    """An execute() whose keywords are not the examples' ``<kind>_map=<kind>_map`` (seen:
    ``trash_bin_map=gripper_map``, which the API takes and then fails on)."""
    if not line.lstrip().startswith("execute("):
        return False
    pairs = _EXECUTE_KEYWORD.findall(line)
    names = [k for k, _ in pairs]
    return (any(k not in _MAP_KINDS or v != k for k, v in pairs)
            or len(names) != len(set(names)))


def _with_aliases(line: str, aliases: dict[str, str]) -> str:
    """``line`` with each renamed variable (``rot_map``) under its canonical name, outside
    string literals."""
    if not aliases:
        return line
    parts = re.split(r"""('[^']*'|"[^"]*")""", line)
    for i in range(0, len(parts), 2):
        for old, new in aliases.items():
            parts[i] = re.sub(rf"\b{re.escape(old)}\b", new, parts[i])
    return "".join(parts)


def canonical_execute(lines: list[str]) -> str | None:
    """The execute() the examples would write here: the movable, the latest affordance
    map, and every other map assigned since the last execute() (the composer prompt's
    examples all follow this). None without a movable or an affordance map."""
    assigned = [m.group(4) for x in lines if (m := _MAP_ASSIGNMENT.match(x))]
    if not any(x.lstrip().startswith("movable =") for x in lines) or "affordance_map" not in assigned:
        return None
    last = max((i for i, x in enumerate(lines) if x.lstrip().startswith("execute(")), default=-1)
    fresh = {m.group(4) for x in lines[last + 1:] if (m := _MAP_ASSIGNMENT.match(x))}
    if not fresh:
        return None                    # nothing new to execute with: a repeat
    kinds = [k for k in _MAP_KINDS if k == "affordance_map" or k in fresh]
    return "execute(movable, " + ", ".join(f"{k}={k}" for k in kinds) + ")"


def _repeats(line: str, lines: list[str]) -> bool:
    """A statement that repeats an earlier one with nothing reassigned in between.

    ``execute(movable, affordance_map=affordance_map)`` twice is a second, different
    motion when the maps were reassigned between the two calls; with nothing changed it
    is the paper's "repeated identical calls" failure.
    """
    if line not in lines:
        return False
    last = len(lines) - 1 - lines[::-1].index(line)
    return not any(_ASSIGNMENT.match(x) for x in lines[last + 1:])


def _skeleton_position(skeleton: list[str], statements: list[str]) -> int:
    """Where the program stands in the example's skeleton: after its k-th execute(), at
    the example's line after its k-th execute() plus what was written since. A program
    with a line the example lacks (a rotation map) is then still told to lift after the
    grasp, not to open the gripper (seen: the safety scene's letter opener)."""
    done = [i for i, x in enumerate(statements) if x.lstrip().startswith("execute(")]
    marks = [i for i, x in enumerate(skeleton) if x.lstrip().startswith("execute(")]
    if not done or len(done) > len(marks):
        return len(statements)
    return marks[len(done) - 1] + 1 + (len(statements) - done[-1] - 1)


def _passes(code: str, policy: CheckPolicy) -> bool:
    try:
        parse_checked(code, policy)
    except CodeRejected:
        return False
    return True


@dataclass
class Decoded:
    code: str
    prompt_tokens: int = 0
    new_tokens: int = 0
    cached_tokens: int = 0
    calls: int = 0
    seconds: float = 0.0
    repairs: list[str] = field(default_factory=list)
    end_reason: str = "end"
    #: Object chosen at each object slot, in order (planner slots and repairs).
    slot_choices: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class DecoderLimits:
    max_new_tokens: int = 256        # per program (a repair's discarded tokens count)
    max_statements: int = 10
    max_calls: int = 12              # generate calls per program, repairs included
    max_repairs: int = 4


class ConstrainedDecoder:
    def __init__(self, llm: LanguageModel, lexicon: frozenset[str],
                 limits: DecoderLimits | None = None):
        self.llm = llm
        self.lexicon = frozenset(w.lower() for w in lexicon)
        self.limits = limits or DecoderLimits()

    def decode(self, *, prefix: str, prompt: str, policy: CheckPolicy, objects: list[str],
               steering: Steering, object_slots: bool = False, skeleton: list[str] | None = None,
               decision_lines: bool = False, slot_objects: list[str] | None = None,
               literal_objects: list[str] | None = None,
               slot_sequence: list[str] | None = None) -> Decoded:
        """Generate a program after ``prefix + prompt``; return only lines that pass.

        ``skeleton`` holds how each line of the most similar example begins: when the
        model would end the program with fewer statements than that example has, the
        next line is started with the example's opener and the model goes on (the
        default model ends "pick up" programs after the grasp, before the lift).
        ``decision_lines`` keeps one ``# Decision: <object>`` line (its object chosen with
        options): the planner's own choice when no decision LMP ran. ``slot_objects``
        narrows the options of object slots (default: all of ``objects``, or the object of
        the program's own decision line once it has one): given a decision, the planner
        acts on it. ``literal_objects`` narrows the objects a string literal may name
        (default: all of ``objects``): a value-map helper asked about "the chocolate" may
        detect the chocolate, not the pasta beside it. ``slot_sequence`` fixes the object
        of the first, second, ... object slot (a put-into: the movable, then the
        receptacle); slots after it fall back to ``slot_objects``.
        """
        limits = self.limits
        out = Decoded(code="")
        started = time.perf_counter()
        scene_policy = policy.with_scene(objects)
        literal_objects = [o for o in (literal_objects or ()) if o in objects] or list(objects)
        allowed_words = {o.lower() for o in literal_objects} | {"gripper", "table"}
        scene_words = {o.lower() for o in objects}
        lines: list[str] = []
        pending = ""                 # the current line's text that is already decided
        decided_slots: set[int] = set()   # lengths of line heads whose slot is decided
        tokens_left = limits.max_new_tokens
        repairs_made = 0
        forced = 0
        aliases: dict[str, str] = {}   # a misnamed map variable -> its canonical name
        #: text to read again without a model call, and whether the model had finished
        carry: tuple[str, bool] | None = None
        carried = 0

        def program() -> str:
            return "".join(line + "\n" for line in lines)

        def end_or_continue():
            """The model wants to end: go on along the skeleton if the program is short."""
            nonlocal forced
            statements = sum(1 for x in lines if not x.startswith("#"))
            at = _skeleton_position(skeleton or [], [x for x in lines if not x.startswith("#")])
            if skeleton and at < len(skeleton) and forced < len(skeleton):
                forced += 1
                opener = skeleton[at]
                # an opener ending in a quote, "(" or a space is a line begun, not a line
                if not opener.endswith(("'", '"', "(", " ")):
                    if _repeats(opener, lines):   # the program has it already: it is done
                        return ("end", "end")
                    opener += "\n"           # a whole line: it is complete
                return ("open", opener, f"line {statements + 1} started with {opener!r}")
            return ("end", "end")

        while True:
            if carry is not None:
                # the model's own text after an object it picked itself: no new call
                text, finished = carry
                carry = None
            else:
                if out.calls >= limits.max_calls:
                    out.end_reason = "calls"
                    break
                if tokens_left <= 0:
                    out.end_reason = "tokens"
                    break
                # A line that starts with "#" ends the program (save the planner's own
                # decision line), the first one too: the stop may begin at the prompt's end.
                ends_at_comment = not decision_lines or any(
                    x.startswith(DECISION_LINE) for x in lines)
                reply = self._generate(out, prefix, prompt + program() + pending, steering,
                                       stop=PROGRAM_STOPS, max_new_tokens=tokens_left,
                                       stop_from_prompt=ends_at_comment)
                tokens_left -= reply.new_tokens
                text = pending + reply.text
                finished = reply.finish_reason in ("stop", "eos")
            pending = ""
            raw_lines = text.split("\n")
            action: tuple[str, ...] | None = None
            for i, line in enumerate(raw_lines):
                line = line.rstrip()
                is_last = i == len(raw_lines) - 1
                if decision_lines and line.startswith(DECISION_LINE.strip()):
                    if any(x.startswith(DECISION_LINE) for x in lines):
                        action = ("end", "second decision")
                        break
                    chosen = line[len(DECISION_LINE):].strip()
                    if len(DECISION_LINE) not in decided_slots or chosen not in objects:
                        action = ("slot", DECISION_LINE, "decision")
                        break
                    if is_last and not finished:
                        action = ("end", "tokens")
                        break
                    lines.append(DECISION_LINE + chosen)
                    decided_slots.clear()
                    # the planner acts on its own decision, as it would on a decision LMP's
                    slot_objects = slot_objects or [chosen]
                    continue
                if not line.strip() and not is_last:
                    continue                      # a blank line inside the program
                if not line.strip() or line.lstrip().startswith("#"):
                    action = end_or_continue()
                    break
                repair = self._find_repair(line, allowed_words, object_slots, decided_slots,
                                           scene_words)
                if repair is not None:
                    action = repair
                    break
                named = canonical_map_name(_with_aliases(line, aliases))
                if named != line and not (is_last and not finished):
                    old = line.split("=")[0].strip()
                    new = named.split("=")[0].strip()
                    if old != new and old.isidentifier():
                        aliases[old] = new
                        out.repairs.append(f"renamed {old!r} after its helper: {new!r}")
                    line = named
                try:
                    if odd_execute(line) and not (is_last and not finished):
                        raise CodeRejected("execute() keywords are not <kind>_map=<kind>_map")
                    parse_checked(program() + line + "\n", scene_policy)
                except CodeRejected as e:
                    fixed = (canonical_execute(lines) if line.lstrip().startswith("execute(")
                             else None)
                    if fixed is not None and fixed != line and _passes(
                            program() + fixed + "\n", scene_policy) and not _repeats(fixed, lines):
                        # the model's execute() names a map it never assigned (seen:
                        # "affondance_map"): the one the examples would write stands in, and
                        # the model goes on after it (the lift)
                        lines.append(fixed)
                        decided_slots.clear()
                        out.repairs.append(f"replaced line {line!r} ({e.reason}) with {fixed!r}")
                        action = ("open", "", "")
                    elif is_last and not finished:   # cut mid-line by the token budget
                        action = ("end", "tokens")
                    else:
                        action = ("end", f"invalid: {e.reason}")
                        out.repairs.append(f"dropped line {line!r}: {e.reason}")
                    break
                if _repeats(line, lines):
                    action = ("end", "repeat")
                    out.repairs.append(f"dropped repeated line {line!r}")
                    break
                lines.append(line)
                decided_slots.clear()
                if len(lines) >= limits.max_statements:
                    action = ("end", "max_statements")
                    break
            if action is None:
                if not finished:
                    out.end_reason = "tokens"
                    break
                action = end_or_continue()   # the model stopped at its end marker
            if action[0] == "end":
                out.end_reason = action[1]
                break
            # a repair: decide an object with options, then go on generating the line
            kind, head = action[0], action[1]
            note = action[2] if len(action) > 2 else ""
            replaced = action[3] if len(action) > 3 else None
            if kind != "slot":
                repairs_made += 1
                if repairs_made > limits.max_repairs:
                    out.end_reason = "repairs"
                    break
            if kind in ("close", "open"):
                pending = head + "\n" if kind == "close" else head  # a closed line is complete
                if note:
                    out.repairs.append(note)
                continue
            choices = (slot_objects if kind in ("slot", "task") and slot_objects
                       else literal_objects)
            if kind in ("slot", "task") and slot_sequence:
                filled = sum(1 for x in lines if _COMPOSER_TASK.search(x))
                if filled < len(slot_sequence):
                    choices = [slot_sequence[filled]]
            choice = self._choose_object(out, prefix, prompt + program() + head, choices, steering)
            out.slot_choices.append(choice)
            if kind in ("repair", "task"):
                out.repairs.append(f"{note} -> {choice!r}")
            if replaced and choice.isidentifier():
                # `pasta = detect('` repaired to the granola: name the variable after what
                # it holds, or the model goes on as if it held the pasta (seen: it then
                # copied the example of the object it named, not of the query)
                head = re.sub(rf"^(\s*){re.escape(replaced)}(\s*=)", rf"\g<1>{choice}\g<2>", head)
            decided_slots.add(len(head))
            # The model wrote this very object at the slot and went on: what it wrote after
            # it is its own greedy continuation of the same text, so it is kept and read
            # again instead of asking for it anew (the planner's "pick up the <object>").
            written = "\n".join(raw_lines[i:])
            after = written[len(head) + len(choice):]
            # (the object ends where its line or its string does; once per slot)
            if (kind in ("slot", "task") and written.startswith(head + choice)
                    and after[:1] in ("\n", '"', "'") and carried < limits.max_calls):
                carried += 1
                carry = (written, finished)
                continue
            pending = head + choice
        out.code = program()
        out.seconds = time.perf_counter() - started
        return out

    # ------------------------------------------------------------------ helpers
    def _find_repair(self, line: str, allowed_words: set[str], object_slots: bool,
                     decided_slots: set[int], scene_words: AbstractSet[str] = frozenset()):
        """The first place in ``line`` the constraints change, or None if it is fine."""
        if object_slots:
            slot = _PLANNER_SLOT.search(line)
            if slot and slot.end() not in decided_slots:
                return ("slot", line[:slot.end()], "slot")
            for task in _COMPOSER_TASK.finditer(line):
                body = task.group(2)
                if any(re.search(rf"\b{re.escape(w)}\b", body, re.IGNORECASE)
                       for w in allowed_words):
                    continue
                articles = list(_ARTICLE.finditer(body))
                head = (line[:task.start(2) + articles[-1].end()] if articles
                        else line[:task.start(2)] + "pick up the ")
                if len(head) in decided_slots:
                    continue              # decided here already: leave it to the checker
                return ("task", head, f"sub-task {task.group(0) + ')'!r} names no scene object")
        for literal in _STRING.finditer(line):
            body_start = literal.start(2)
            for word in _WORD.finditer(literal.group(2)):
                token = word.group(0).lower()
                at = body_start + word.start()
                if token == "or":
                    quote = literal.group(1)
                    head = line[:at].rstrip() + quote + ")"
                    return ("close", head, f"cut 'or' in {literal.group(0)!r}")
                if token in self.lexicon and token not in allowed_words:
                    why = ("is not named by the query" if token in scene_words
                           else "is not in the scene")
                    return ("repair", line[:at], f"object {word.group(0)!r} {why}",
                            word.group(0))
        return None

    def _generate(self, out: Decoded, prefix: str, prompt: str, steering: Steering, **kw):
        out.calls += 1
        reply = self.llm.generate(GenerateRequest(prefix=prefix, prompt=prompt,
                                                  steering=steering, temperature=0.0, **kw))
        generation = reply.generations[0]
        out.prompt_tokens += generation.prompt_tokens
        out.new_tokens += generation.new_tokens
        out.cached_tokens += generation.cached_tokens
        return generation

    def _choose_object(self, out: Decoded, prefix: str, prompt: str, objects: list[str],
                       steering: Steering) -> str:
        if len(objects) == 1:            # nothing to choose: no model call
            return objects[0]
        generation = self._generate(out, prefix, prompt, steering, options=list(objects),
                                    max_new_tokens=16)
        return generation.text if generation.text in objects else objects[0]
