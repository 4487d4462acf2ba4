"""The calibrator's state, rebuilt from events alone.

Everything here is a pure function of the events applied, in log order: replaying the
same log gives the same state, and so the same alphas. Applying an event twice (same
``event_id``) changes nothing.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.events import (
    AlphaUpdated,
    DecisionCurveComputed,
    EpisodeClosed,
    EventBase,
    ProjectionsComputed,
    RatingSubmitted,
    ReferenceCurveComputed,
    SteeringVectorTrained,
    TaskRequested,
)
from services.calibrator.alpha import AlphaResult, compute_alpha
from services.calibrator.episode_alpha import EpisodeAlphaResult, RatedEpisode, search_alpha
from services.calibrator.reference import Reference


@dataclass
class Rating:
    event_id: str
    user_id: str
    episode_id: str | None
    weight: float
    query: str
    continuation: str
    origin: str
    #: the one concept the rating is about (RatingSubmitted.concept); None: any
    concept: str | None = None


@dataclass
class EpisodeInfo:
    """What the calibrator needs of a closed episode to search alpha with it."""

    user_id: str
    instruction: str
    chosen: str | None
    objects: list[str]
    attributes: list[str]


@dataclass
class VectorMeta:
    vector_id: str
    num_layers: int
    steering_layers: list[int]


@dataclass
class RatingRejected:
    code: str
    message: str


@dataclass
class CalibratorState:
    eps: float = 1e-6
    min_separation: float = 0.3
    min_each: int = 2
    layer_override: list[int] | None = None

    seen: set[str] = field(default_factory=set)
    ratings: dict[str, Rating] = field(default_factory=dict)
    #: per user: rating key -> event id. An episode's key is the episode (the latest
    #: rating of an episode replaces the earlier one); an import's is its event id.
    user_ratings: dict[str, dict[str, str]] = field(default_factory=dict)
    episodes: dict[str, str] = field(default_factory=dict)       # episode -> user
    vectors: dict[str, VectorMeta] = field(default_factory=dict)  # concept -> current
    #: (rating event id, concept, vector id) -> projections on the first component
    projections: dict[tuple[str, str, str], np.ndarray] = field(default_factory=dict)
    second: dict[tuple[str, str, str], np.ndarray] = field(default_factory=dict)
    published: dict[tuple[str, str], AlphaUpdated] = field(default_factory=dict)
    closed: dict[str, EpisodeInfo] = field(default_factory=dict)     # episode -> info
    #: (episode, concept, vector id) -> the decision curve recorded for it
    curves: dict[tuple[str, str, str], DecisionCurveComputed] = field(default_factory=dict)
    #: episodes whose task set its own alpha (sweeps, baselines): nobody's learned alpha
    overridden: set[str] = field(default_factory=set)
    #: pull of the text alpha on the episode search (episode_alpha.search_alpha)
    prior_weight: float = 0.05
    #: concept -> its reference scale (reference.py; files, not events)
    references: dict[str, Reference] = field(default_factory=dict)
    #: concept -> the latest reference curve recorded for it
    reference_curves: dict[str, ReferenceCurveComputed] = field(default_factory=dict)

    # -- applying events ------------------------------------------------------------
    def apply(self, event: EventBase) -> tuple[set[tuple[str, str]], RatingRejected | None]:
        """Apply one event. Returns the (user, concept) pairs whose alpha may have
        changed, and the reason a rating was rejected (if it was)."""
        if event.event_id in self.seen:
            return set(), None
        self.seen.add(event.event_id)
        if isinstance(event, TaskRequested):
            self.episodes.setdefault(event.episode_id, event.user_id)
            self.user_ratings.setdefault(event.user_id, {})
            if event.alpha_override is not None:
                self.overridden.add(event.episode_id)
        elif isinstance(event, EpisodeClosed):
            self.episodes.setdefault(event.episode_id, event.user_id)
            self.user_ratings.setdefault(event.user_id, {})
            self.closed[event.episode_id] = EpisodeInfo(
                event.user_id, event.instruction, event.chosen_object, list(event.objects),
                list(event.attributes))
        elif isinstance(event, DecisionCurveComputed):
            self.curves[(event.episode_id, event.concept, event.vector_id)] = event
            owner = self.episodes.get(event.episode_id)
            if owner is not None:
                return {(owner, event.concept)}, None
        elif isinstance(event, ReferenceCurveComputed):
            self.reference_curves[event.concept] = event
            return {(u, event.concept) for u in self.user_ratings}, None
        elif isinstance(event, RatingSubmitted):
            return self._apply_rating(event)
        elif isinstance(event, ProjectionsComputed):
            key = (event.rating_event_id, event.concept, event.vector_id)
            # indexed by layer id (llm_steer sends all layers, in order)
            first = np.full(max(event.layer_ids) + 1 if event.layer_ids else 0, np.nan)
            first[event.layer_ids] = event.first
            self.projections[key] = first
            if event.second:
                second = np.full(len(first), np.nan)
                second[event.layer_ids] = [np.nan if v is None else v for v in event.second]
                self.second[key] = second
            rating = self.ratings.get(event.rating_event_id)
            if rating is not None:
                return {(rating.user_id, event.concept)}, None
        elif isinstance(event, SteeringVectorTrained):
            old = self.vectors.get(event.concept)
            layers = (old.steering_layers if old and old.num_layers == event.num_layers
                      else default_layers(event.num_layers))
            self.vectors[event.concept] = VectorMeta(event.vector_id, event.num_layers, layers)
            return {(u, event.concept) for u in self.user_ratings}, None
        elif isinstance(event, AlphaUpdated):
            self.published[(event.user_id, event.concept)] = event
        return set(), None

    def check_rating(self, event: RatingSubmitted) -> RatingRejected | None:
        if event.origin == "episode":
            if event.episode_id is None:
                return RatingRejected("missing_episode", "a rating of an episode names it")
            owner = self.episodes.get(event.episode_id)
            if owner is None:
                return RatingRejected("unknown_episode",
                                      f"no episode {event.episode_id} in the log")
            if owner != event.user_id:
                return RatingRejected("wrong_user", f"episode {event.episode_id} belongs "
                                      f"to {owner}, not {event.user_id}")
        if event.weight == 0:
            return None  # neutral: stored, weighs nothing
        return None

    def _apply_rating(self, event: RatingSubmitted):
        rejected = self.check_rating(event)
        if rejected:
            return set(), rejected
        r = Rating(event.event_id, event.user_id, event.episode_id, event.weight,
                   event.query, event.continuation, event.origin, event.concept)
        self.ratings[r.event_id] = r
        key = r.episode_id if r.origin == "episode" and r.episode_id else r.event_id
        self.user_ratings.setdefault(r.user_id, {})[key] = r.event_id
        return {(r.user_id, c) for c in self.vectors if self.about(r, c)}, None

    def update_vector(self, concept: str, vector_id: str, num_layers: int,
                      steering_layers: list[int]) -> bool:
        """What llm_steer says its current vector is. True if it changed."""
        old = self.vectors.get(concept)
        self.vectors[concept] = VectorMeta(vector_id, num_layers, list(steering_layers))
        return old is None or old.vector_id != vector_id or old.steering_layers != steering_layers

    # -- reading ---------------------------------------------------------------------
    def known_user(self, user: str) -> bool:
        return user in self.user_ratings

    def all_active_ratings(self) -> list[Rating]:
        """Every user's current ratings (an episode's latest rating only)."""
        return [self.ratings[eid] for ids in self.user_ratings.values() for eid in ids.values()]

    def active_ratings(self, user: str) -> list[Rating]:
        return [self.ratings[eid] for eid in self.user_ratings.get(user, {}).values()]

    def missing_projections(self, concept: str,
                            among: list[Rating] | None = None) -> list[Rating]:
        """Active ratings with no projections for the concept's current vector (only
        those in ``among`` when given: a live rating need not scan every rating)."""
        vec = self.vectors.get(concept)
        if vec is None:
            return []
        if among is None:
            among = self.all_active_ratings()
        return [r for r in among if self.about(r, concept)
                and (r.event_id, concept, vec.vector_id) not in self.projections]

    def about(self, rating: Rating, concept: str) -> bool:
        """Is this rating evidence about ``concept``? A rating that names its concept
        (an imported pair's ``concept``): only about that one, so a disposal rating
        never moves healthiness. Another imported text: yes (the paper's method asks
        every concept; the relevance test decides). An episode: only if its scene's
        objects carry the concept as an attribute (a snack choice says nothing about
        safety); an episode the log recorded no scene for (older logs) counts for every
        concept, as before."""
        if rating.concept is not None:
            return rating.concept == concept
        if rating.origin != "episode" or rating.episode_id is None:
            return True
        info = self.closed.get(rating.episode_id)
        if info is None or not info.attributes:
            return True
        return concept in info.attributes

    def searchable(self, rating: Rating, concept: str) -> bool:
        """An episode rating the episode search can use for ``concept``."""
        if rating.origin != "episode" or rating.episode_id is None or rating.weight == 0:
            return False
        info = self.closed.get(rating.episode_id)
        return bool(info and info.chosen and len(info.objects) >= 2
                    and concept in info.attributes)

    def missing_curves(self, concept: str, among: list[Rating] | None = None
                       ) -> list[tuple[str, EpisodeInfo]]:
        """Rated episodes with no decision curve for the concept's current vector."""
        vec = self.vectors.get(concept)
        if vec is None:
            return []
        if among is None:
            among = self.all_active_ratings()
        out, seen = [], set()
        for r in among:
            if (self.searchable(r, concept) and r.episode_id is not None
                    and r.episode_id not in seen
                    and (r.episode_id, concept, vec.vector_id) not in self.curves):
                seen.add(r.episode_id)
                out.append((r.episode_id, self.closed[r.episode_id]))
        return out

    def episode_alpha(self, user: str, concept: str, prior: float
                      ) -> EpisodeAlphaResult | None:
        vec = self.vectors.get(concept)
        if vec is None:
            return None
        rated = []
        for r in self.active_ratings(user):
            if not self.searchable(r, concept) or r.episode_id is None:
                continue
            curve = self.curves.get((r.episode_id, concept, vec.vector_id))
            if curve is None:
                continue
            info = self.closed[r.episode_id]
            assert info.chosen is not None  # searchable: the episode chose an object
            rated.append(RatedEpisode(
                r.episode_id, info.chosen, r.weight, tuple(curve.alphas),
                tuple(dict(zip(curve.objects, row)) for row in curve.probabilities)))
        return search_alpha(rated, prior=prior, prior_weight=self.prior_weight)

    def reference_curve(self, concept: str) -> ReferenceCurveComputed | None:
        """The recorded reference curve of ``concept`` if it is for the current vector
        and reference file, else None."""
        ref, vec = self.references.get(concept), self.vectors.get(concept)
        curve = self.reference_curves.get(concept)
        if ref is None or vec is None or curve is None:
            return None
        if curve.vector_id != vec.vector_id or curve.reference_id != ref.reference_id:
            return None
        return curve

    def level_alpha(self, concept: str, level: float | None
                    ) -> tuple[str, EpisodeAlphaResult] | None:
        """(the reference object nearest ``level`` among those the decision picks at some
        alpha, the alpha at which it picks it on the reference curve), or None without a
        level or a current curve."""
        curve = self.reference_curve(concept)
        if level is None or curve is None:
            return None
        # only objects the decision picks somewhere on the grid: a level nearest one it
        # never picks (pasta on the default model) goes to the nearest it can be steered to
        picked = {curve.objects[max(range(len(row)), key=row.__getitem__)]
                  for row in curve.probabilities}
        target = self.references[concept].nearest(level, among=picked)
        found = search_alpha([RatedEpisode(
            f"reference:{concept}", target, 1.0, tuple(curve.alphas),
            tuple(dict(zip(curve.objects, row)) for row in curve.probabilities))])
        return (target, found) if found is not None else None

    def layers_for(self, concept: str) -> list[int]:
        vec = self.vectors[concept]
        return self.layer_override or vec.steering_layers

    def matrix(self, ratings: list[Rating], concept: str) -> tuple[np.ndarray, np.ndarray, list[Rating]]:
        """Projections [n, layers] at the layers used, weights [n], for rated
        interactions whose projections are known."""
        vec = self.vectors[concept]
        layers = self.layers_for(concept)
        rows, weights, used = [], [], []
        for r in ratings:
            p = self.projections.get((r.event_id, concept, vec.vector_id))
            if p is None or r.weight == 0:
                continue
            rows.append(p[layers])
            weights.append(r.weight)
            used.append(r)
        if not rows:
            return np.zeros((0, len(layers))), np.zeros(0), []
        return np.vstack(rows), np.array(weights), used

    def alpha(self, user: str, concept: str, ratings: list[Rating] | None = None
              ) -> AlphaResult | None:
        if concept not in self.vectors:
            return None
        ratings = self.active_ratings(user) if ratings is None else ratings
        ratings = [r for r in ratings if self.about(r, concept)]
        x, w, used = self.matrix(ratings, concept)
        # every rating says it is about this concept: relevant without the separation test
        declared = bool(used) and all(r.concept == concept for r in used)
        return compute_alpha(x, w, self.layers_for(concept), eps=self.eps,
                             min_separation=self.min_separation, min_each=self.min_each,
                             declared=declared)


def default_layers(num_layers: int) -> list[int]:
    """llm_steer's default steering layers (0.4 to 0.8 of the depth), used when the
    calibrator replays without llm_steer to ask."""
    start, end = int(round(0.4 * num_layers)), int(round(0.8 * num_layers))
    return list(range(start, max(start + 1, end)))
