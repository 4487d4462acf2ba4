"""What a request asks of the robot in a scene: which task, and what the decision chooses.

The scene file's task (``ResetReply.task``, schemas.sim.SceneTask) says what requests in
that scene are about: "grasp" (bring the user an object; with ``requires``, only objects
that can do the job are options) or "put_into" (put the scene's movable into one of its
receptacles; the decision chooses the receptacle). A request may also say it outright:
"put the bottle into the trash bin" names the movable and the receptacle, and then there
is nothing to decide.

Everything is checked here, after the reset and before any motion: a request that names
a receptacle the scene does not have, or puts something into an object that is not a
receptacle, is a :class:`TaskError` (the episode closes as ``bad_request``, ``ask``
exits 2).
"""
from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass

from schemas.sim import ExecuteReply, ResetReply, SceneObject, task_options
from services.planner.decision import spoken

GRASP, PUT_INTO = "grasp", "put_into"

#: "put/place/drop/throw/toss X into/in/inside Y": the request names where X goes.
_PUT = re.compile(r"\b(?:put|place|drop|throw|toss)\s+(?P<movable>.+?)\s+"
                  r"(?:into|inside|in)\s+(?P<target>.+?)\s*[.!?]*\s*$", re.IGNORECASE)
#: "throw X away", "get rid of X", "dispose of X", "bin X": X goes into a receptacle.
_DISPOSE = re.compile(r"\b(?:throw\s+(?P<a>.+?)\s+(?:away|out)|get\s+rid\s+of\s+(?P<b>.+?)"
                      r"|dispose\s+of\s+(?P<c>.+?)|bin\s+(?P<d>.+?))\s*(?:[,.!?]|$)",
                      re.IGNORECASE)
_ARTICLES = re.compile(r"^(?:the|a|an|this|that|my|your)\s+", re.IGNORECASE)


class TaskError(ValueError):
    """A request the scene cannot serve; ``str()`` says why and what the scene has."""

    code = "bad_task"


@dataclass(frozen=True)
class TaskPlan:
    kind: str
    #: what the decision chooses among, in the listed order (the receptacles for put_into)
    options: list[str]
    #: the concept the choice is about (the scene task's), None: the objects' attributes
    concept: str | None = None
    #: put_into: the object to put
    movable: str | None = None
    #: put_into: the receptacle the request named (then no decision runs)
    receptacle: str | None = None


def _match(phrase: str, objects: list[SceneObject]) -> SceneObject | None:
    words = _ARTICLES.sub("", phrase.strip().lower()).strip()
    for obj in objects:
        if words in (obj.name, spoken(obj.name)):
            return obj
    return None


def resolve_task(instruction: str, reset: ResetReply, listed: list[str]) -> TaskPlan:
    """The task this request asks for in this scene (see the module docstring)."""
    scene_task = reset.task
    objects = list(reset.objects)
    order = {name: i for i, name in enumerate(listed)}

    def in_listed_order(names: list[str]) -> list[str]:
        return sorted(names, key=lambda n: order.get(n, len(order)))

    receptacles = [o.name for o in objects if o.receptacle]
    concept = scene_task.concept if scene_task is not None else None
    put = _PUT.search(instruction)
    if put is not None:
        target_phrase = _ARTICLES.sub("", put.group("target").strip())
        target = _match(target_phrase, objects)
        have = (f"its receptacles: {', '.join(receptacles)}" if receptacles
                else "it has no receptacles")
        if target is None:
            raise TaskError(f"the request puts something into {target_phrase!r}, "
                            f"which is not in scene {reset.scene!r} ({have})")
        if not target.receptacle:
            raise TaskError(f"{target.name!r} in scene {reset.scene!r} is not a receptacle: "
                            f"nothing can be put into it ({have})")
        movable = _match(put.group("movable"), objects)
        if movable is None and scene_task is not None and scene_task.movable:
            movable = next(o for o in objects if o.name == scene_task.movable)
        if movable is None or movable.receptacle or movable.fixed:
            raise TaskError(f"the request puts {put.group('movable').strip()!r} somewhere, "
                            f"but that is no object the robot can move in scene "
                            f"{reset.scene!r}")
        return TaskPlan(kind=PUT_INTO, options=in_listed_order(receptacles), concept=concept,
                        movable=movable.name, receptacle=target.name)
    if scene_task is not None and scene_task.kind == PUT_INTO:
        return TaskPlan(kind=PUT_INTO, options=in_listed_order(receptacles), concept=concept,
                        movable=scene_task.movable)
    return TaskPlan(kind=GRASP, options=in_listed_order(task_options(scene_task, objects)),
                    concept=concept)


def judge_put_into(plan: TaskPlan, receptacle: str | None, executions: list[ExecuteReply]
                   ) -> tuple[str | None, str | None, bool, tuple[str, str] | None]:
    """(grasped object, receptacle it came to rest in, success, (failure mode, reason) or
    None) of a put-into episode's executions: success is the movable grasped and lifted,
    let go, and at rest in ``receptacle`` (the decision's, or the request's)."""
    movable = plan.movable
    grasped = movable if any(x.lifted and x.grasped_object == movable for x in executions) \
        else next((x.grasped_object for x in reversed(executions) if x.grasped_object), None)
    released = [x for x in executions if x.released_object is not None]
    placed_in = released[-1].placed_in if released else None
    if grasped != movable:
        return grasped, placed_in, False, ("no_grasp", f"the {movable} was never grasped "
                                           "and lifted")
    if not released:
        return grasped, None, False, ("not_released", f"the {movable} was never let go")
    if placed_in is None:
        return grasped, None, False, ("not_placed", f"the {movable} came to rest outside "
                                      "every receptacle")
    if placed_in != receptacle:
        return grasped, placed_in, False, ("wrong_receptacle", f"the {movable} went into "
                                           f"the {placed_in}, not the {receptacle}")
    return grasped, placed_in, True, None


class DecisionContexts:
    """What recent decisions were about (grasp, or which receptacle a movable goes into),
    by request and options: a decision curve asked for later uses the same prompt."""

    def __init__(self, size: int = 4096):
        self.size = size
        self._known: OrderedDict[tuple, tuple[str, str | None]] = OrderedDict()

    @staticmethod
    def _key(instruction: str, options: list[str]) -> tuple:
        return (instruction.strip(), tuple(sorted(options)))

    def remember(self, instruction: str, options: list[str], kind: str,
                 movable: str | None) -> None:
        key = self._key(instruction, options)
        self._known[key] = (kind, movable)
        self._known.move_to_end(key)
        while len(self._known) > self.size:
            self._known.popitem(last=False)

    def movable_for(self, instruction: str, options: list[str], kind: str | None = None,
                    movable: str | None = None) -> str | None:
        """The movable of a put-into decision (None: a grasp). An explicit ``kind`` (the
        curve request's) wins over what was remembered, and that over what the request
        says ("throw this bottle away": the bottle; a reference curve, asked for before
        any episode ran, has only the request)."""
        if kind == GRASP:
            return None
        if kind == PUT_INTO and movable:
            return movable
        known = self._known.get(self._key(instruction, options))
        if known is not None:
            return (movable or known[1]) if known[0] == PUT_INTO else None
        return movable or disposed_object(instruction)


def disposed_object(instruction: str) -> str | None:
    """What a request asks to throw away, as a name ("throw this bottle away": bottle),
    or None when it asks no such thing."""
    found = _DISPOSE.search(instruction) or _PUT.search(instruction)
    if found is None:
        return None
    phrase = next((g for g in found.groups() if g), "") if found.re is _DISPOSE \
        else found.group("movable")
    words = _ARTICLES.sub("", phrase.strip().lower()).strip()
    if words in ("it", "this", "that", "them", "these", "those") \
            or not re.fullmatch(r"[a-z][a-z0-9 _]{0,63}", words):
        return None
    return words.replace(" ", "_")
