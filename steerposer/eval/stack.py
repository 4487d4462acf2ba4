"""The running system an experiment needs: services alive (:func:`ServiceStack`, on
:mod:`steerposer.stack`), the concept vector trained, the reference users' alpha learned.
"""
from __future__ import annotations

import functools
import json
import time
from pathlib import Path

from rich.console import Console

from steerposer.cli_common import call
from steerposer.cli_errors import CliError
from steerposer.rated_pairs import import_events, load_rated_pairs
from steerposer.stack import ServiceStack as _ServiceStack

REPO = Path(__file__).resolve().parents[2]
USERS_DIR = REPO / "datasets" / "users"
CONCEPTS_DIR = REPO / "datasets" / "concepts"

NEEDS = {
    "sweep": ["event_log", "llm_steer", "sim", "planner"],
    "users": ["event_log", "llm_steer", "sim", "calibrator", "planner"],
    "table2": ["event_log", "llm_steer", "calibrator"],
    "loop": ["event_log", "llm_steer", "sim", "calibrator", "planner"],
}

console = Console(stderr=True)     # stdout is reserved for --json


def say(message: str) -> None:
    console.print(f"eval: {message}", highlight=False)


#: The generic :class:`steerposer.stack.ServiceStack`, saying things as ``eval:``.
ServiceStack = functools.partial(_ServiceStack, label="eval", console=console)


# ---------------------------------------------------------------------------------------
# What the experiments need inside the running system
# ---------------------------------------------------------------------------------------
def vectors(bus):
    """llm_steer's VectorsReply (model id, vectors with explained variance)."""
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest

    return call(bus, KEY_VECTORS, VectorsRequest(action="list"), VectorsReply, timeout=60)


def llm_work(bus) -> dict | None:
    """llm_steer's counts of choose rows and projections so far, by where they came from
    (computed, memory, result store), or None when it does not answer (an older
    llm_steer): the report says what the model computed and what it read."""
    from schemas.llm import KEY_STATUS, LlmStatus, LlmStatusRequest

    try:
        status = call(bus, KEY_STATUS, LlmStatusRequest(), LlmStatus, timeout=10)
    except CliError:
        return None
    return {"choice_rows": status.choice_rows.model_dump(),
            "projections": status.projections.model_dump(),
            "result_store": status.result_store}


def llm_work_between(before: dict | None, after: dict | None) -> dict | None:
    """What llm_steer did between two :func:`llm_work` readings (a stack the eval did not
    start has counted other work before it)."""
    if before is None or after is None:
        return None
    return {kind: {k: after[kind][k] - before[kind].get(k, 0) for k in after[kind]}
            for kind in ("choice_rows", "projections")} | {"result_store": after["result_store"]}


def ensure_vector(bus, concept: str):
    """The concept's vector info; trains it from the built-in dataset when missing."""
    from schemas.llm import KEY_VECTORS, VectorsReply, VectorsRequest

    reply = vectors(bus)
    for v in reply.vectors:
        if v.concept == concept:
            return reply, v
    dataset = CONCEPTS_DIR / f"{concept}.json"
    if not dataset.is_file():
        raise CliError(f"llm_steer has no {concept!r} vector and there is no {dataset} to "
                       "train it from", 1)
    # the built-in way (its narrative and decision-format datasets), so the eval measures
    # the vector a first start trains, not a variant of it
    say(f"llm_steer has no {concept!r} vector: training the built-in one "
        f"({dataset.relative_to(REPO).parent}/{concept}*.json)")
    with console.status(f"training the {concept} vector"):
        reply = call(bus, KEY_VECTORS, VectorsRequest(action="train_builtin", concept=concept),
                     VectorsReply, timeout=1800)
    return reply, reply.trained


def calibrator_alpha(bus, user: str, concept: str, settled: bool = False):
    """The calibrator's current AlphaUpdated for (user, concept), or None. ``settled``:
    None while some of the user's ratings are still pending (an import being taken in)."""
    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from spine.errors import RequestFailed, Unavailable

    try:
        reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user, concept=concept), AlphaReply,
                            timeout=60)
    except RequestFailed as e:
        if e.code == "unknown_user":          # no ratings yet: nothing learned
            return None
        raise CliError(f"calibrator: {e.code}: {e.message}", 1) from None
    except (Unavailable, TimeoutError) as e:
        raise CliError(f"calibrator: {e}", 1) from None
    if settled and reply.pending:
        return None
    return next((a for a in reply.alphas if a.concept == concept), None)


def ensure_user_alpha(bus, user: str, concept: str, vector_id: str, timeout: float = 900.0):
    """Import the reference user's rated history (idempotent: the import's event ids are
    content hashes) and wait until the calibrator's alpha covers all of it with the
    current vector. Returns the AlphaUpdated."""
    return ensure_user_alphas(bus, [user], concept, vector_id, timeout)[user]


def ensure_user_alphas(bus, users: list[str], concept: str, vector_id: str,
                       timeout: float = 900.0) -> dict:
    """:func:`ensure_user_alpha` for several users: every history that is not in yet is
    published first, then each user is waited for (the calibrator projects them in
    batches meanwhile). Returns user -> AlphaUpdated."""
    from steerposer.eval.plan import history_file

    reference_wait = 120.0

    def learned(a, want: int, waited: float) -> bool:
        # relevant texts steer by the user's level once the concept's reference curve is
        # in (services/calibrator/reference.py); give the planner a while to compute it
        return (a is not None and a.n_ratings >= want and a.vector_id == vector_id
                and (a.method != "texts" or not a.relevant or waited > reference_wait))

    wanted: dict[str, int] = {}
    done: dict = {}
    for user in users:
        path = history_file(user)
        pairs = load_rated_pairs(path)
        # a history about several concepts (nora: food and disposal) teaches each one only
        # from the pairs about it (or about no concept in particular)
        want = 2 * sum(1 for p in pairs if p.get("concept") in (None, concept))
        current = calibrator_alpha(bus, user, concept, settled=True)
        if learned(current, want, 0.0):
            done[user] = current
            continue
        wanted[user] = want
        shown = path.relative_to(REPO) if path.is_relative_to(REPO) else path
        say(f"importing {user}'s rated history ({shown}, {want} ratings)")
        for event in import_events(user, pairs, source="eval"):
            bus.publish(event)
    if wanted and not bus.flush(timeout=30):
        raise CliError(f"{bus.pending} rating(s) of {', '.join(wanted)} not acknowledged by "
                       "event_log", 1)
    started = time.monotonic()
    deadline = started + timeout
    for user, want in wanted.items():
        current = None
        with console.status(f"the calibrator is learning {user}'s alpha"):
            while time.monotonic() < deadline:
                current = calibrator_alpha(bus, user, concept, settled=True)
                if learned(current, want, time.monotonic() - started):
                    done[user] = current
                    break
                time.sleep(0.5)
        if user not in done:
            raise CliError(f"the calibrator did not learn {user}'s {concept} alpha from {want} "
                           f"ratings in {timeout:.0f} s (last: "
                           f"{json.dumps(current.model_dump(mode='json')) if current else None})",
                           1)
    return {user: done[user] for user in users}
