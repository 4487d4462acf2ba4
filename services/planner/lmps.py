"""The Language Model Programs: their prompts, their API, and the runtime that calls them.

VoxPoser's hierarchy (paper II, III.B), with prompts written for this project
(``prompts/*.txt``):

- ``planner``         instruction -> ``composer("<step>")`` calls
- ``composer``        step -> ``parse_query_obj``, value-map helpers, ``execute(...)``
- ``parse_query_obj`` description -> ``ret_val = detect('<object>')``
- ``get_{affordance,avoidance,gripper,rotation,velocity}_map`` -> code that builds a
  voxel map into ``ret_val``; the sandbox turns it into a function re-run against the
  current scene whenever ``execute`` needs the map.
- ``decision``        not code: "which of these objects serves this request for this
  user?" answered in words (llm_steer's ``choose`` over the scene's object names). The
  design's probes found steering moves this choice in the right direction, while
  steering the code-writing context did not; its answer goes to the planner as a
  ``# Decision:`` line.

Each code LMP's prompt is the cacheable prefix (identical on every call, so llm_steer's
prefix KV cache covers it); the varying part is the objects line, the query and, for the
planner, the decision.
"""
from __future__ import annotations

import hashlib
import json
import re
import time
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

from schemas.llm import ChooseRequest, GenerateRequest, Steering
from services.planner.code_check import CheckPolicy, parse_checked
from services.planner.decision import DEFAULT_SCORING, DecisionScorer, DecisionScoring, spoken
from services.planner.decoding import ConstrainedDecoder, Decoded, DecoderLimits
from services.planner.llm_client import LanguageModel
from services.planner.program_store import ProgramStore
from services.planner.value_maps import MAP_KINDS

PROMPTS_DIR = Path(__file__).with_name("prompts")
#: The calls a first episode makes, by the prompts' own examples (the planner LMP
#: copies them): their prefixes are computed when the planner starts
#: (:meth:`LmpRuntime.warm_prefix`), so the user's first ask does not wait ~5 s for them.
WARM_CALLS = (("planner", "grab me a snack"),
              ("composer", "pick up the apple"),
              ("composer", "drop it into the tub"),
              ("get_affordance_map", "the center of the apple"),
              ("get_affordance_map", "a point 15cm above the apple"),
              ("get_gripper_map", "open everywhere except 1cm around the apple"))
#: the object of the warm-up's prompt line (any scene object: names are not part of the
#: examples' order)
WARM_OBJECT = "apple"
MAP_LMPS = tuple(f"get_{kind}_map" for kind in MAP_KINDS)
CODE_LMPS = ("planner", "composer", "parse_query_obj") + MAP_LMPS
DECISION_LMP = "decision"
ALL_LMPS = CODE_LMPS + (DECISION_LMP,)


def _policy(functions, max_statements: int) -> CheckPolicy:
    return CheckPolicy(functions=frozenset(functions),
                       object_name_functions=frozenset({"detect", "parse_query_obj"}),
                       max_statements=max_statements)


#: How the planner's put-into programs begin, line by line, up to the object slot (the
#: openers of planner.txt's put-into examples). Its prompt is fixed (the prefix cache),
#: so its skeleton would be the last example's, one line: the default model ended the
#: program after the pick-up there (bench/bench_tasks.py: 0 of 3 put the bottle away).
PUT_INTO_PLANNER_SKELETON = ['composer("pick up the ', 'composer("drop it into the ']


def lmp_policies() -> dict[str, CheckPolicy]:
    """The API each LMP's code may call: exactly what its prompt shows, no more."""
    geometry = {"detect", "cm2index", "set_voxel_by_radius"}
    policies = {
        "planner": _policy({"composer"}, 6),
        "composer": _policy({"parse_query_obj", "execute", *MAP_LMPS}, 10),
        "parse_query_obj": _policy({"detect"}, 3),
    }
    for kind in MAP_KINDS:
        policies[f"get_{kind}_map"] = _policy(geometry | {f"get_empty_{kind}_map"}, 10)
    return policies


@cache
def load_prompt(lmp: str) -> tuple[str, str]:
    """(prompt text, prompt id = name@sha256[:10]) of an LMP."""
    path = PROMPTS_DIR / f"{lmp}.txt"
    if not path.is_file():
        raise FileNotFoundError(f"no prompt for LMP {lmp!r} at {path}")
    text = path.read_text(encoding="utf-8")
    return text, f"{lmp}@{hashlib.sha256(text.encode()).hexdigest()[:10]}"


@cache
def prompt_parts(lmp: str) -> tuple[str, tuple[str, ...]]:
    """(header, examples) of a code LMP's prompt; each example starts at "# objects = "."""
    text, _ = load_prompt(lmp)
    header, *rest = text.split("# objects = ")
    return header, tuple("# objects = " + block for block in rest)


_WORDS = re.compile(r"[a-z]+")
_NUMBERS = re.compile(r"\d+")
_STOPWORDS = frozenset({"the", "a", "of", "to", "me", "i", "it", "and", "you", "my"})


def _words(text: str, objects) -> set[str]:
    names = {o.lower() for o in objects}
    return {w for w in _WORDS.findall(text.lower()) if w not in _STOPWORDS and w not in names}


def ordered_prefix(lmp: str, query: str) -> str:
    """The prompt with its examples ordered least to most similar to ``query``.

    A 135M model copies the nearest example: measured on the default model, "the center
    of the apple" came out as the "20cm to the left" example when that one stood last.
    Ordering by word overlap (object names ignored) puts the best match right before the
    query. There are few distinct helper queries, so the few orders stay in llm_steer's
    prefix cache.
    """
    header, examples = prompt_parts(lmp)
    lexicon = object_lexicon()
    # numbers count too: "20cm above" is nearer the 20 cm example than the 15 cm one
    query_words = _words(query, lexicon) | set(_NUMBERS.findall(query))

    def similarity(example: str) -> float:
        asked = re.search(r"# Query: (.*)", example)
        text = asked.group(1) if asked else ""
        words = _words(text, lexicon) | set(_NUMBERS.findall(text))
        union = words | query_words
        return len(words & query_words) / len(union) if union else 0.0

    ranked = sorted(range(len(examples)), key=lambda i: (similarity(examples[i]), i))
    return header + "".join(examples[i] for i in ranked)


def line_opener(line: str, lexicon: frozenset[str], allowed: frozenset[str] = frozenset()
                ) -> str | None:
    """How a line begins, up to where the scene decides: through the first quote, or the
    whole line when it names no object; None when even the opener names an object (other
    than one in ``allowed``)."""
    quote = min((i for i in (line.find("'"), line.find('"')) if i >= 0), default=-1)
    opener = line[:quote + 1] if quote >= 0 else line
    # an allowed name's own words too: kitchen_knife's "knife" is another scene's object
    allowed = allowed | {w for name in allowed for w in _WORDS.findall(name.lower())}
    if (_words(opener, ()) & lexicon) - allowed:
        if quote >= 0:
            return None
        cut = line.find("(")
        opener = line[:cut + 1] if cut >= 0 else ""
        if not opener or (_words(opener, ()) & lexicon) - allowed:
            return None
    return opener


def _example_object_map(example_query: str, query: str, objects, lexicon) -> dict[str, str]:
    """{example's object: this query's object} when each query names exactly one object.

    "open everywhere except 1cm around the mug" (the example) and "... the chocolate"
    (the query, chocolate in the scene) give {"mug": "chocolate"}: the example's
    ``mug = detect('mug')`` then opens this program as ``chocolate = detect('``.
    """
    theirs = [w for w in _WORDS.findall(example_query.lower()) if w in lexicon]
    # by name, not by word: "the trash_bin" names trash_bin, whose words are trash, bin
    ours = [o.lower() for o in _named_objects(query, objects)]
    if len(set(theirs)) == 1 and len(set(ours)) == 1:
        return {theirs[0]: ours[0]}
    return {}


def _named_objects(query: str, objects) -> list[str]:
    """The scene objects a query names, in scene order ("around the chocolate": chocolate)."""
    words = set(_WORDS.findall(query.lower()))
    return [o for o in objects if set(_WORDS.findall(o.lower())) <= words]


def example_skeleton(prefix: str, query: str | None = None, objects=()) -> list[str]:
    """Openers of the code lines of the prompt's last (most similar) example, up to the
    first line whose opener would name an example object.

    Given this call's ``query`` and scene ``objects``, the example's one object is read
    as this query's one object first, so an opener such as ``mug = detect('`` is not a
    dead end (the default model sometimes writes only a comment for a helper query)."""
    example = prefix.rsplit("# Query:", 1)[-1].split("\n")
    last = example[1:]
    lexicon = object_lexicon()
    mapping = _example_object_map(example[0], query, objects, lexicon) if query else {}
    allowed = frozenset(mapping.values())
    out = []
    for line in last:
        if line.startswith("#"):
            if line.startswith("# done"):
                break
            continue
        for theirs, ours in mapping.items():
            line = re.sub(rf"\b{re.escape(theirs)}\b", ours, line)
        opener = line_opener(line, lexicon, allowed)
        if opener is None:
            break
        out.append(opener)
    return out


def exact_example_program(prefix: str, query: str, objects=()) -> str | None:
    """The code of the prompt's example whose query is ``query`` word for word (case and
    final punctuation aside), when it names no object; else None."""
    def norm(text: str) -> str:
        return " ".join(text.lower().split()).rstrip(".?! ")
    if _named_objects(query, objects) or _words(query, ()) & object_lexicon():
        return None
    for example in prefix.split("# Query:")[1:]:
        asked, _, body = example.partition("\n")
        if norm(asked) != norm(query):
            continue
        lines = []
        for line in body.split("\n"):
            if line.startswith("# done") or line.startswith("# objects = "):
                break
            if line.strip() and not line.startswith("#"):
                lines.append(line)
        return "".join(line + "\n" for line in lines) or None
    return None


@cache
def object_lexicon(extra=()) -> frozenset[str]:
    """Words that name objects: the prompts' example objects and every sim scene's objects.

    The decoder treats such a word inside a string literal as an object reference, which
    must then be in the scene. Read from the files so a new scene extends it by itself.
    """
    words = set(extra)
    for lmp in CODE_LMPS:
        text, _ = load_prompt(lmp)
        for line in text.splitlines():
            if line.startswith("# objects = "):
                words.update(json.loads(line.removeprefix("# objects = ").replace("'", '"')))
    scenes = Path(__file__).resolve().parent.parent / "sim" / "scenes"
    for scene_file in sorted(scenes.glob("*.json")) if scenes.is_dir() else ():
        try:
            data = json.loads(scene_file.read_text(encoding="utf-8"))
            words.update(o["name"] for o in data.get("objects", []))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return frozenset(w.lower() for w in words)


def lmp_prompt(lmp: str, query: str, objects: list[str], decision: str | None = None) -> str:
    """The varying part after the prompt prefix (the query line always ends with '.')."""
    query = " ".join(query.split()).rstrip(".?! ") + ("?" if query.rstrip().endswith("?") else ".")
    lines = [f"# objects = {list(objects)!r}", f"# Query: {query}"]
    if decision is not None:
        lines.append(f"# Decision: {decision}")
    return "\n".join(lines) + "\n"


@dataclass
class LmpCall:
    """One LMP call: what was asked, what came back. Becomes an LmpCodeGenerated event."""

    lmp: str
    prompt_id: str
    query: str
    code: str
    steering: dict[str, float]
    layers: list[int]
    prompt_tokens: int = 0
    new_tokens: int = 0
    cached_tokens: int = 0
    seconds: float = 0.0
    llm_calls: int = 0
    from_cache: bool = False
    repairs: list[str] = field(default_factory=list)
    end_reason: str = ""
    slot_choices: list[str] = field(default_factory=list)
    probabilities: dict[str, float] = field(default_factory=dict)
    ran: bool = False
    error: str | None = None


def _program_logic_id() -> str:
    """Digest of the planner code that turns the model's output into a program (this
    module, constrained decoding and the checks): part of a saved program's key, so a
    planner whose decoding changed never answers from programs the old one made."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for name in ("lmps.py", "decoding.py", "code_check.py"):
        digest.update((here / name).read_bytes())
    return digest.hexdigest()[:16]


PROGRAM_LOGIC_ID = _program_logic_id()


class LmpRuntime:
    """Calls LMPs: prompt + scene objects -> model (constrained) -> code (or a decision)."""

    def __init__(self, llm: LanguageModel, *, decoder_limits: DecoderLimits | None = None,
                 lmp_cache: bool = True, planner_object_slots: bool = True,
                 order_examples: bool = True, decision_style: str = "narrative",
                 decision_scoring: DecisionScoring | None = None,
                 store: ProgramStore | None = None):
        self.llm = llm
        self.policies = lmp_policies()
        self.decoder = ConstrainedDecoder(llm, object_lexicon(), decoder_limits)
        self.lmp_cache = lmp_cache
        self.planner_object_slots = planner_object_slots
        self.order_examples = order_examples
        if decision_style not in ("narrative", "chat"):
            raise ValueError(f"decision_style is 'narrative' or 'chat', not {decision_style!r}")
        self.decision_style = decision_style
        self.decision_scorer = DecisionScorer(llm, load_prompt("decision")[0].rstrip("\n"),
                                              decision_scoring or DEFAULT_SCORING)
        self._cache: dict[tuple, LmpCall] = {}
        #: Unsteered programs on disk, for a planner started again (``lmp_cache`` on).
        self.store = store if lmp_cache else None
        #: "<model id>|<decoder>" of the model that answers now (:meth:`refresh_identity`);
        #: None: unknown, and the store is neither read nor written.
        self.identity: str | None = None
        #: The last identity llm_steer told (what the in-memory cache's programs are of).
        self._served_by: str | None = None

    def refresh_identity(self) -> None:
        """Ask which model and decoder serve (once per episode: llm_steer may have been
        restarted with another model since the last one). A different one than before
        empties the in-memory cache too: its programs were another model's."""
        if not self.lmp_cache:
            return
        identity = self.llm.identity()
        if identity is not None and self._served_by not in (None, identity):
            self._cache.clear()
        if identity is not None:
            self._served_by = identity
        self.identity = identity

    def _saved(self, steering: Steering) -> tuple[ProgramStore, str] | None:
        """The store, and the identity its entries are saved under, for a call with this
        steering; None: memory only (no store, the model unknown, or steered)."""
        if self.store is None or self.identity is None or not steering.is_zero():
            return None      # a steered program also depends on the vector: memory only
        return self.store, f"{self.identity}|{PROGRAM_LOGIC_ID}"

    def prefix_for(self, lmp: str, query: str) -> str:
        """The few-shot prefix a call of ``lmp`` for ``query`` is sent with. The planner's
        stays fixed: its requests vary with every user, so a fixed prefix keeps
        llm_steer's prefix cache warm; its object comes from slots anyway."""
        ordered = self.order_examples and lmp != "planner"
        return ordered_prefix(lmp, query) if ordered else load_prompt(lmp)[0]

    def warm_prefix(self, lmp: str, query: str) -> float:
        """Have llm_steer compute (and keep in its prefix cache) the prefix that a call of
        ``lmp`` for ``query`` is sent with: one unsteered 1-token generate. Seconds taken.
        An object name in ``query`` does not change the prefix (examples are ordered by
        their other words)."""
        reply = self.llm.generate(GenerateRequest(
            prefix=self.prefix_for(lmp, query), prompt=lmp_prompt(lmp, query, [WARM_OBJECT]),
            max_new_tokens=1))
        return reply.seconds

    def code(self, lmp: str, query: str, objects: list[str], steering: Steering,
             decision: str | None = None, slot_sequence: list[str] | None = None) -> LmpCall:
        """One code LMP's program. ``slot_sequence`` (the planner of a put-into task: the
        movable, then the receptacle) fixes the object of each ``composer("... the
        <object>")`` slot in turn, as a decision fixes the one object of a grasp."""
        if lmp not in CODE_LMPS:
            raise ValueError(f"unknown code LMP {lmp!r}; expected one of {CODE_LMPS}")
        _, prompt_id = load_prompt(lmp)
        prefix = self.prefix_for(lmp, query)
        # Greedy decoding is a function of (prompt, steering): the same call gives the same
        # code, so a repeat is answered from the cache (VoxPoser caches LMP calls too).
        key = (lmp, prefix, query, tuple(objects), decision, tuple(slot_sequence or ()),
               steering.model_dump_json())
        cacheable = self.lmp_cache
        saved = self._saved(steering)
        if saved is not None and key not in self._cache:
            store, saved_as = saved
            entry = store.get(saved_as, key)
            if entry is not None:
                self._cache[key] = LmpCall(
                    lmp=lmp, prompt_id=prompt_id, query=query, code=entry["code"],
                    steering=dict(steering.alpha), layers=list(steering.layers or []),
                    end_reason=str(entry.get("end_reason", "")),
                    slot_choices=[str(c) for c in entry.get("slot_choices", [])])
        if cacheable and key in self._cache:
            hit = self._cache[key]
            return LmpCall(lmp=lmp, prompt_id=prompt_id, query=query, code=hit.code,
                           steering=dict(steering.alpha), layers=list(steering.layers or []),
                           from_cache=True, end_reason=hit.end_reason,
                           slot_choices=list(hit.slot_choices))
        exact = exact_example_program(prefix, query, objects) if lmp in MAP_LMPS else None
        if exact is not None:
            # The query is an example's query word for word and names no object: the
            # example is its program. Measured on the default model (bench_tasks, eco):
            # asked "open everywhere" with that example right before the query, it wrote
            # "closed everywhere"'s ``gripper_map[:, :, :] = 0`` (the two programs share
            # their first line), so no put-into let go of the bottle.
            parse_checked(exact, self.policies[lmp].with_scene(objects))
            call = LmpCall(lmp=lmp, prompt_id=prompt_id, query=query, code=exact,
                           steering=dict(steering.alpha), layers=list(steering.layers or []),
                           end_reason="example")
            if cacheable:
                self._cache[key] = call
            return call
        decoded: Decoded = self.decoder.decode(
            prefix=prefix, prompt=lmp_prompt(lmp, query, objects, decision),
            policy=self.policies[lmp], objects=objects, steering=steering,
            object_slots=(lmp == "planner" and self.planner_object_slots),
            skeleton=(PUT_INTO_PLANNER_SKELETON if lmp == "planner" and slot_sequence
                      else example_skeleton(prefix, query, objects)),
            decision_lines=(lmp == "planner" and decision is None),
            slot_objects=[decision] if decision in objects else None,
            slot_sequence=[o for o in slot_sequence or () if o in objects] or None,
            literal_objects=(_named_objects(query, objects) if lmp in MAP_LMPS else None))
        call = LmpCall(lmp=lmp, prompt_id=prompt_id, query=query, code=decoded.code,
                       steering=dict(steering.alpha), layers=list(steering.layers or []),
                       prompt_tokens=decoded.prompt_tokens, new_tokens=decoded.new_tokens,
                       cached_tokens=decoded.cached_tokens, seconds=decoded.seconds,
                       llm_calls=decoded.calls, repairs=decoded.repairs,
                       end_reason=decoded.end_reason, slot_choices=decoded.slot_choices)
        if cacheable and decoded.code:
            self._cache[key] = call
            if saved is not None:
                store, saved_as = saved
                store.put(saved_as, key, code=call.code, end_reason=call.end_reason,
                          slot_choices=call.slot_choices, lmp=lmp, query=query)
        return call

    def decision_template(self, movable: str | None = None) -> tuple[str, str]:
        """(template, prompt id) of the narrative decision: "brought the user the ..."
        for a grasp, "dropped it into the ..." when ``movable`` goes into a receptacle. The
        id names the scoring too (``decision@<prompt>+scoring@<weights>``): a curve recorded
        under other weights is another decision."""
        scoring = self.decision_scorer.scoring_id
        if movable is None:
            return self.decision_scorer.template, f"{load_prompt('decision')[1]}+{scoring}"
        text, prompt_id = load_prompt("decision_put")
        return text.rstrip("\n").replace("{movable}", spoken(movable)), f"{prompt_id}+{scoring}"

    def decide(self, instruction: str, objects: list[str], steering: Steering,
               movable: str | None = None) -> LmpCall:
        """The decision LMP: which scene object serves this request (steered ``choose``).

        Two phrasings (``decision_style``): "narrative" (default) completes a sentence
        about what the robot brought; "chat" is the design's system line ("Reply with the
        object name only"). Measured on the default model with llm_steer's healthiness
        vector (docs/planner.md): the narrative phrasing moved with alpha in the right
        direction, the chat phrasing hardly moved — the vector was trained on narrative
        food sentences, and steering works best in the context it was trained in.

        ``movable`` given: which receptacle it goes into (``prompts/decision_put.txt``,
        narrative only).
        """
        lmp = "decision" if self.decision_style == "narrative" else "decision_chat"
        template, prompt_id = load_prompt(lmp)
        started = time.perf_counter()
        if self.decision_style == "narrative" or movable is not None:
            template, prompt_id = self.decision_template(movable)
            best, probabilities = self.decision_scorer.decide(
                instruction.strip(), list(objects), steering,
                template if movable is not None else None)
            return LmpCall(lmp=DECISION_LMP, prompt_id=prompt_id, query=instruction, code=best,
                           steering=dict(steering.alpha), layers=list(steering.layers or []),
                           prompt_tokens=0, new_tokens=0,
                           seconds=time.perf_counter() - started, llm_calls=1,
                           probabilities=probabilities, slot_choices=[best])
        listed = ", ".join(objects)
        request = ChooseRequest(prompt=instruction, options=list(objects), chat=True,
                                system=template.strip().format(objects=listed),
                                steering=steering)
        reply = self.llm.choose(request)
        probabilities = {o.strip(): p for o, p in reply.options.items()}
        best = max(probabilities, key=probabilities.__getitem__)
        return LmpCall(lmp=DECISION_LMP, prompt_id=prompt_id, query=instruction, code=best,
                       steering=dict(steering.alpha), layers=list(steering.layers or []),
                       prompt_tokens=0, new_tokens=0, seconds=time.perf_counter() - started,
                       llm_calls=1, probabilities=probabilities, slot_choices=[best])
