"""Paper Table II, Fig. 7 and Fig. 8: what the calibrator learned per layer, how much of
the contrast the concept's first component explains, and where each user's rated
interactions fall on the first two components.

Sources, all through the running system: the calibrator's per-layer table
(``steerposer/calibrator/alpha``), llm_steer's vector list (explained variance per
layer), and the ProjectionsComputed events in the log joined with the ratings they
belong to (``steerposer/log/query``).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from schemas.events import AlphaUpdated, ProjectionsComputed, RatingSubmitted, parse_event
from steerposer.cli_common import call


@dataclass
class UserProjections:
    user: str
    layer_ids: list[int]
    #: one row per rated interaction: projection on the first / second component per layer
    first: np.ndarray            # [n_ratings, n_layers]
    second: np.ndarray           # [n_ratings, n_layers] (nan when not recorded)
    weight: np.ndarray           # [n_ratings]: >0 liked, <0 disliked


@dataclass
class Table2Data:
    concept: str
    model_id: str
    vector_id: str
    explained_variance: dict[str, list[float]]      # concept -> per layer
    steering_layers: list[int]
    alphas: dict[str, AlphaUpdated]                 # user -> the calibrator's current
    projections: dict[str, UserProjections] = field(default_factory=dict)


def read_projections(bus, users: list[str], concept: str, vector_id: str) -> dict[str, UserProjections]:
    """ProjectionsComputed of the users' ratings with the current vector, joined with
    the ratings' scores, from the event log."""
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest

    names = ", ".join(f"'{u}'" for u in users)   # user ids match NAME_PATTERN: no quotes
    reply = call(bus, QUERY_KEY, QueryRequest(sql=(
        "select payload from events where type in ('projections_computed', 'rating_submitted') "
        f"and user_id in ({names}) order by seq"), max_rows=1_000_000), QueryReply, timeout=120)
    ratings: dict[str, RatingSubmitted] = {}
    projections: dict[str, dict[str, ProjectionsComputed]] = {u: {} for u in users}
    for (payload,) in reply.rows:
        event = parse_event(payload)
        if isinstance(event, RatingSubmitted):
            ratings[event.event_id] = event
        elif (isinstance(event, ProjectionsComputed) and event.concept == concept
              and event.vector_id == vector_id):
            projections[event.user_id][event.rating_event_id] = event
    out = {}
    for user in users:
        items = [(p, ratings[rid]) for rid, p in projections[user].items()
                 if rid in ratings and ratings[rid].weight != 0]
        if not items:
            continue
        layer_ids = items[0][0].layer_ids
        items = [(p, r) for p, r in items if p.layer_ids == layer_ids]
        first = np.array([p.first for p, _ in items], dtype=float)
        second = np.array([[np.nan if s is None else s for s in (p.second or [None] * len(layer_ids))]
                           for p, _ in items], dtype=float)
        out[user] = UserProjections(user, list(layer_ids), first, second,
                                    np.array([r.weight for _, r in items], dtype=float))
    return out


def auc(liked: np.ndarray, disliked: np.ndarray) -> float | None:
    """P(a liked projection > a disliked one), ties half (Mann-Whitney U / (n1 n2)).

    0.5: the component does not separate what the user liked from what they disliked;
    1 (or 0): it separates them perfectly (liked higher, or lower)."""
    liked = liked[~np.isnan(liked)]
    disliked = disliked[~np.isnan(disliked)]
    if len(liked) == 0 or len(disliked) == 0:
        return None
    diff = liked[:, None] - disliked[None, :]
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


def separation(p: UserProjections) -> list[dict]:
    """Per layer: how well the first and the second component separate liked from disliked.

    ``auc_first`` keeps its direction (the first component's sign is fixed so that the
    concept's compliant side projects higher): > 0.5 means the user liked the compliant
    side. ``sep_second`` is max(AUC, 1 - AUC) of the second component, in [0.5, 1]."""
    liked, disliked = p.weight > 0, p.weight < 0
    out = []
    for j, layer in enumerate(p.layer_ids):
        second = auc(p.second[liked, j], p.second[disliked, j])
        out.append({"layer": layer,
                    "auc_first": auc(p.first[liked, j], p.first[disliked, j]),
                    "auc_second": second,
                    # the second component's sign is arbitrary (PCA fixes only the first's):
                    # how far it separates, in either direction
                    "sep_second": None if second is None else max(second, 1.0 - second)})
    return out


def collect(bus, users: list[str], concept: str) -> Table2Data:
    from steerposer.eval import stack

    reply, vector = stack.ensure_vector(bus, concept)
    alphas = stack.ensure_user_alphas(bus, users, concept, vector.vector_id)
    return Table2Data(
        concept=concept, model_id=reply.model_id, vector_id=vector.vector_id,
        explained_variance={v.concept: list(v.explained_variance) for v in reply.vectors},
        steering_layers=list(vector.steering_layers), alphas=alphas,
        projections=read_projections(bus, users, concept, vector.vector_id))


def to_json(data: Table2Data) -> dict:
    """Everything the report and the figures need, as JSON (table2.json): the report can
    be rebuilt from it without the services."""
    return {
        "concept": data.concept, "model_id": data.model_id, "vector_id": data.vector_id,
        "explained_variance": data.explained_variance, "steering_layers": data.steering_layers,
        "alphas": {u: json.loads(a.model_dump_json()) for u, a in data.alphas.items()},
        "separation": {u: separation(p) for u, p in data.projections.items()},
        "projections": {u: {"layer_ids": p.layer_ids, "first": _nan_to_none(p.first),
                            "second": _nan_to_none(p.second), "weight": p.weight.tolist()}
                        for u, p in data.projections.items()},
    }


def projections_from_json(doc: dict) -> dict[str, UserProjections]:
    out = {}
    for user, p in doc.get("projections", {}).items():
        n_layers = len(p["layer_ids"])
        out[user] = UserProjections(
            user, list(p["layer_ids"]),
            np.array(p["first"], dtype=float).reshape(-1, n_layers),
            np.array([[np.nan if v is None else v for v in row] for row in p["second"]],
                     dtype=float).reshape(-1, n_layers),
            np.array(p["weight"], dtype=float))
    return out


def _nan_to_none(a: np.ndarray) -> list:
    return [[None if np.isnan(v) else float(v) for v in row] for row in a]
