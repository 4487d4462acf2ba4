"""The calibrator: each user's alpha per concept, learned from their ratings.

One loop owns the state (``_run``): on start it replays the event log, asks llm_steer
for the current vectors and any missing projections (recorded as ProjectionsComputed,
so the next replay needs no model), publishes AlphaUpdated where alpha changed, then
applies live events one at a time. It holds nothing that the log can't rebuild.
"""
from __future__ import annotations

import logging
import queue
import random
import threading
import time

import numpy as np

from schemas.calibrator import (
    KEY_ALPHA,
    KEY_VALIDATE,
    AlphaReply,
    AlphaRequest,
    HeldOutPair,
    ValidateReply,
    ValidateRequest,
)
from schemas.events import (
    AlphaUpdated,
    DecisionCurveComputed,
    EpisodeClosed,
    ErrorRaised,
    EventBase,
    ProjectionsComputed,
    RatingSubmitted,
    SteeringVectorTrained,
    TaskRequested,
    parse_event,
)
from schemas.llm import (
    KEY_CHOOSE,
    KEY_PROJECT,
    KEY_VECTORS,
    ChooseReply,
    ChooseRequest,
    ProjectItem,
    ProjectReply,
    ProjectRequest,
    Steering,
    VectorsReply,
    VectorsRequest,
)
from schemas.log import REPLAY_KEY, ReplayChunk, ReplayRequest
from schemas.planner import KEY_DECISION_CURVE, DecisionCurveReply, DecisionCurveRequest
from services.calibrator.episode_alpha import DEFAULT_GRID
from services.calibrator.settings import CalibratorSettings
from services.calibrator.state import CalibratorState, Rating
from steerposer.bus import Bus, RequestFailed, ServiceError, Unavailable

log = logging.getLogger("steerposer.calibrator")
SERVICE = "calibrator"
REPLAYED_TYPES = [TaskRequested, EpisodeClosed, RatingSubmitted, ProjectionsComputed,
                  DecisionCurveComputed, SteeringVectorTrained, AlphaUpdated]


class CalibratorService:
    def __init__(self, bus: Bus, settings: CalibratorSettings | None = None):
        self.bus = bus
        self.settings = settings or CalibratorSettings()
        self.state = CalibratorState(eps=self.settings.eps,
                                     min_separation=self.settings.min_separation,
                                     min_each=self.settings.min_each,
                                     layer_override=self.settings.explicit_layers())
        self.lock = threading.RLock()
        self.inbox: queue.Queue = queue.Queue()
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="calibrator", daemon=True)
        #: llm_steer did not answer: don't ask again before this (monotonic) time; 0: it
        #: answered the last time. Asking
        #: on every live rating cost the bus's 1 s "is anybody serving" grace each, so a
        #: burst of ratings while llm_steer was down stalled the loop for that many seconds.
        self._llm_retry_at = 0.0
        #: the same for the planner's decision curves
        self._planner_retry_at = 0.0
        #: ratings fully taken in: applied, and the alpha they changed published
        self._absorbed: set[str] = set()
        #: episode id -> [(deadline, rating)]: live ratings that came before their episode
        self._parked: dict[str, list[tuple[float, RatingSubmitted]]] = {}

    # -- life cycle ----------------------------------------------------------------
    def start(self) -> "CalibratorService":
        # subscribe before replaying so nothing falls between the two; the state
        # ignores what it has already seen
        self.bus.subscribe(REPLAYED_TYPES, self.inbox.put)
        self._thread.start()
        self.bus.serve(KEY_ALPHA, AlphaRequest, self._alpha)
        self.bus.serve(KEY_VALIDATE, ValidateRequest, self._validate)
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        self.replay()
        self.refresh_vectors()
        self.fill_projections()
        self.fill_curves(wait=self.settings.planner_wait_seconds)
        self.publish_changed({(u, c) for u in self.state.user_ratings for c in self.state.vectors})
        self.bus.declare_alive(SERVICE)
        self.ready.set()
        log.info("calibrator ready: %d users, %d ratings, concepts %s",
                 len(self.state.user_ratings), len(self.state.ratings),
                 sorted(self.state.vectors))
        while not self._stop.is_set():
            try:
                event = self.inbox.get(timeout=0.2)
            except queue.Empty:
                self._expire_parked()
                self._retry_missing_projections()
                self._retry_missing_curves()
                continue
            try:
                self.handle_live(event)
                self._expire_parked()  # also under a steady stream, not only when idle
            except Exception:
                log.exception("calibrator: failed on %s %s", event.type, event.event_id)

    # -- replay ----------------------------------------------------------------------
    def replay(self) -> int:
        if not self.bus.wait_alive("event_log", timeout=60):
            log.warning("calibrator: event_log not alive; starting from nothing")
            return 0
        req = ReplayRequest(types=[t.model_fields["type"].default for t in REPLAYED_TYPES])
        n = 0
        for chunk in self.bus.request_stream(REPLAY_KEY, req, ReplayChunk, timeout=300):
            with self.lock:
                for raw in chunk.events:
                    self.state.apply(parse_event(raw))
                    n += 1
        log.info("calibrator: replayed %d events", n)
        return n

    # -- llm_steer -------------------------------------------------------------------
    def refresh_vectors(self) -> bool:
        if not self.bus.wait_alive("llm_steer", timeout=self.settings.llm_wait_seconds):
            log.warning("calibrator: llm_steer not alive; using the vectors the log names")
            return False
        try:
            reply = self.bus.request(KEY_VECTORS, VectorsRequest(action="list"), VectorsReply,
                                     timeout=600)
        except (Unavailable, RequestFailed, TimeoutError) as e:
            log.warning("calibrator: cannot list vectors: %s", e)
            return False
        with self.lock:
            for v in reply.vectors:
                self.state.update_vector(v.concept, v.vector_id, v.num_layers,
                                         v.steering_layers)
        return True

    def fill_projections(self, concepts: list[str] | None = None,
                         among: list[Rating] | None = None) -> int:
        """Project every rated interaction (of ``among``, if given) that has no
        projections for the current vector; record them as events. Returns how many
        were computed."""
        done = 0
        for concept in concepts or sorted(self.state.vectors):
            with self.lock:
                missing = self.state.missing_projections(concept, among)
            for i in range(0, len(missing), self.settings.project_batch):
                batch = missing[i:i + self.settings.project_batch]
                events = self._project(batch, concept)
                if events is None:
                    return done
                with self.lock:
                    for ev in events:
                        self.state.apply(ev)
                for ev in events:
                    self.bus.publish(ev)
                done += len(events)
        return done

    def fill_curves(self, concepts: list[str] | None = None,
                    among: list[Rating] | None = None, wait: float = 0.0) -> int:
        """Ask the planner for the decision curve of every rated episode (of ``among``)
        that has none for the current vector; record them as events."""
        done = 0
        waited = False
        for concept in concepts or sorted(self.state.vectors):
            with self.lock:
                missing = self.state.missing_curves(concept, among)
            for episode_id, info in missing:
                if wait and not waited:
                    waited = True
                    if not self.bus.wait_alive("planner", timeout=wait):
                        log.warning("calibrator: planner not alive; episode ratings wait")
                ev = self._curve(episode_id, info, concept)
                if ev is None:
                    return done
                with self.lock:
                    self.state.apply(ev)
                self.bus.publish(ev)
                done += 1
        return done

    def _curve(self, episode_id: str, info, concept: str) -> DecisionCurveComputed | None:
        if time.monotonic() < self._planner_retry_at:
            return None
        with self.lock:
            vec = self.state.vectors[concept]
        req = DecisionCurveRequest(instruction=info.instruction, objects=info.objects,
                                   concept=concept, alphas=list(DEFAULT_GRID))
        try:
            reply = self.bus.request(KEY_DECISION_CURVE, req, DecisionCurveReply, timeout=300)
        except (Unavailable, RequestFailed, TimeoutError) as e:
            self._planner_retry_at = time.monotonic() + self.settings.llm_retry_seconds
            log.warning("calibrator: no decision curve from the planner (%s); asking again "
                        "in %gs", e, self.settings.llm_retry_seconds)
            return None
        self._planner_retry_at = 0.0
        return DecisionCurveComputed(
            source=SERVICE, episode_id=episode_id, user_id=info.user_id, concept=concept,
            vector_id=vec.vector_id, prompt_id=reply.prompt_id, alphas=reply.alphas,
            objects=list(info.objects),
            probabilities=[[round(p.get(o, 0.0), 6) for o in info.objects]
                           for p in reply.probabilities])

    def _retry_missing_curves(self) -> None:
        if not self._planner_retry_at or time.monotonic() < self._planner_retry_at:
            return
        self._planner_retry_at = 0.0
        if self.fill_curves():
            self.publish_changed({(u, c) for u in self.state.user_ratings
                                  for c in self.state.vectors})

    def precompute_curves(self, event: EpisodeClosed) -> None:
        """Right after an episode closes, its curve for each concept its scene is about:
        so that a rating of it steers the next ask within a second or two."""
        if (not self.settings.eager_curves or not event.chosen_object
                or len(event.objects) < 2 or event.episode_id in self.state.overridden):
            return  # an episode that ran on an alpha override is rarely rated
        with self.lock:
            info = self.state.closed.get(event.episode_id)
            concepts = [c for c in event.attributes if c in self.state.vectors]
            todo = [c for c in concepts
                    if (event.episode_id, c, self.state.vectors[c].vector_id)
                    not in self.state.curves]
        changed: set[tuple[str, str]] = set()
        for concept in todo:
            ev = self._curve(event.episode_id, info, concept)
            if ev is None:
                break
            with self.lock:
                changed |= self.state.apply(ev)[0]
            self.bus.publish(ev)
        self.publish_changed(changed)

    def _expire_parked(self) -> None:
        """Ratings whose episode never came: rejected now, as they would be on replay.

        Episodes are parked in order, so the first one's first deadline is the earliest."""
        now = time.monotonic()
        while self._parked:
            episode, items = next(iter(self._parked.items()))
            if items[0][0] > now:
                return
            del self._parked[episode]
            for _, rating in items:
                self.handle_live(rating, parked=True)

    def _retry_missing_projections(self) -> None:
        """Ratings that came while llm_steer was down count once it is back (tried when
        idle and on live ratings, at most every llm_retry_seconds)."""
        if not self._llm_retry_at or time.monotonic() < self._llm_retry_at:
            return  # llm_steer answered last time (nothing left behind), or not yet due
        self._llm_retry_at = 0.0  # fill_projections sets it again if llm_steer is still out
        if self.fill_projections():
            self.publish_changed({(u, c) for u in self.state.user_ratings
                                  for c in self.state.vectors})

    def _project(self, ratings: list[Rating], concept: str) -> list[ProjectionsComputed] | None:
        if time.monotonic() < self._llm_retry_at:
            return None
        req = ProjectRequest(items=[ProjectItem(query=r.query, continuation=r.continuation)
                                    for r in ratings], concepts=[concept])
        try:
            reply = self.bus.request(KEY_PROJECT, req, ProjectReply, timeout=600)
        except (Unavailable, RequestFailed, TimeoutError) as e:
            self._llm_retry_at = time.monotonic() + self.settings.llm_retry_seconds
            log.warning("calibrator: no projections from llm_steer (%s); asking again in "
                        "%gs", e, self.settings.llm_retry_seconds)
            return None
        out = []
        for r, item in zip(ratings, reply.items):
            for cp in item.projections:
                out.append(ProjectionsComputed.from_layers(
                    cp.layers, source=SERVICE, user_id=r.user_id, rating_event_id=r.event_id,
                    concept=cp.concept, vector_id=cp.vector_id))
        return out

    # -- alpha -----------------------------------------------------------------------
    def alpha_event(self, user: str, concept: str) -> AlphaUpdated | None:
        """The user's alpha for the concept: from their rated episodes when there are
        any (the search, with the paper's text alpha as its prior), else the paper's."""
        with self.lock:
            res = self.state.alpha(user, concept)
            if res is None:
                return None
            vec = self.state.vectors[concept]
            prior = res.alpha if res.relevant else 0.0
            episodes = self.state.episode_alpha(user, concept, prior)
        text_alpha = round(res.alpha, 6)
        if episodes is not None:
            return AlphaUpdated(
                source=SERVICE, user_id=user, concept=concept, alpha=round(episodes.alpha, 6),
                layers=res.layers, n_ratings=res.n_ratings, relevant=True,
                vector_id=vec.vector_id, method="episodes", text_alpha=text_alpha,
                episodes_explained=episodes.explained, episodes_rated=episodes.rated)
        return AlphaUpdated(source=SERVICE, user_id=user, concept=concept,
                            alpha=text_alpha, layers=res.layers,
                            n_ratings=res.n_ratings, relevant=res.relevant,
                            vector_id=vec.vector_id, method="texts", text_alpha=text_alpha,
                            reason=res.reason or None)

    def publish_changed(self, pairs: set[tuple[str, str]]) -> list[AlphaUpdated]:
        out = []
        for user, concept in sorted(pairs):
            ev = self.alpha_event(user, concept)
            if ev is None:
                continue
            with self.lock:
                last = self.state.published.get((user, concept))
            if last is not None and _same_alpha(last, ev):
                continue
            with self.lock:
                self.state.apply(ev)
            self.bus.publish(ev)
            out.append(ev)
        return out

    def handle_live(self, event: EventBase, *, parked: bool = False) -> None:
        if isinstance(event, RatingSubmitted) and event.event_id not in self.state.seen:
            with self.lock:
                rejected = self.state.check_rating(event)
            if rejected and rejected.code == "unknown_episode" and not parked:
                # Live, a rating can overtake the episode it rates: each event type has
                # its own subscription, and Zenoh does not order deliveries across them
                # (in the soak bench 84 of 200 ratings came before their TaskRequested).
                # The log has them in order, so rejecting here would make the live alpha
                # differ from a replay's. Wait for the episode a little.
                self._parked.setdefault(event.episode_id, []).append(
                    (time.monotonic() + self.settings.episode_wait_seconds, event))
                return
            if rejected:
                with self.lock:
                    self.state.seen.add(event.event_id)
                self.bus.publish(ErrorRaised(
                    source=SERVICE, code=rejected.code, message=rejected.message,
                    user_id=event.user_id, episode_id=event.episode_id,
                    offending_event_id=event.event_id))
                self._absorbed.add(event.event_id)
                return
            if (event.origin == "episode" and not parked
                    and event.episode_id not in self.state.closed):
                # The same race with the episode's EpisodeClosed: the search needs the
                # episode's scene and pick, which only EpisodeClosed carries.
                self._parked.setdefault(event.episode_id, []).append(
                    (time.monotonic() + self.settings.episode_wait_seconds, event))
                return
        with self.lock:
            changed, _ = self.state.apply(event)
        if isinstance(event, EpisodeClosed):
            self.precompute_curves(event)
        if isinstance(event, (TaskRequested, EpisodeClosed)):
            # after a TaskRequested a rating may still wait for its EpisodeClosed
            for _, rating in self._parked.pop(event.episode_id, []):
                self.handle_live(rating, parked=isinstance(event, EpisodeClosed))
        if isinstance(event, SteeringVectorTrained):
            self.refresh_vectors()
            self.fill_projections([event.concept])
            self.fill_curves([event.concept])
        elif isinstance(event, RatingSubmitted):
            # Only this rating is new, unless llm_steer failed before (then earlier ones
            # may be missing too): scanning every rating per live rating made importing
            # n ratings O(n^2).
            rating = self.state.ratings.get(event.event_id)
            if self._llm_retry_at:  # it failed before: this one waits with the others
                self._retry_missing_projections()
            elif rating is not None:
                self.fill_projections(among=[rating])
            if rating is not None:
                self.fill_curves(among=[rating])
        self.publish_changed(changed)
        if isinstance(event, RatingSubmitted):
            self._absorbed.add(event.event_id)

    # -- queryables ------------------------------------------------------------------
    def _alpha(self, req: AlphaRequest) -> AlphaReply:
        if not self.ready.wait(timeout=5):
            raise ServiceError("starting", "the calibrator is still replaying the log")
        with self.lock:
            if not self.state.known_user(req.user_id):
                raise ServiceError("unknown_user", f"no ratings or episodes for user "
                                   f"{req.user_id!r}")
            concepts = sorted(self.state.vectors)
        if req.concept is not None:
            if req.concept not in concepts:
                raise ServiceError("unknown_concept", f"no vector for concept "
                                   f"{req.concept!r}; known: {concepts}")
            concepts = [req.concept]
        alphas = [ev for c in concepts if (ev := self.alpha_event(req.user_id, c))]
        applied = None
        if req.rating_event_id is not None:
            applied = req.rating_event_id in self._absorbed
        return AlphaReply(user_id=req.user_id, alphas=alphas, rating_applied=applied)

    def _validate(self, req: ValidateRequest) -> ValidateReply:
        if not self.ready.wait(timeout=5):
            raise ServiceError("starting", "the calibrator is still replaying the log")
        with self.lock:
            if not self.state.known_user(req.user_id):
                raise ServiceError("unknown_user", f"no ratings for user {req.user_id!r}")
            if req.concept not in self.state.vectors:
                raise ServiceError("unknown_concept", f"no vector for {req.concept!r}")
            ratings = self.state.active_ratings(req.user_id)
        return validate(self.state, self.lock, self.bus, req, ratings)


def _same_alpha(a: AlphaUpdated, b: AlphaUpdated) -> bool:
    return (abs(a.alpha - b.alpha) < 1e-6 and a.n_ratings == b.n_ratings
            and a.relevant == b.relevant and a.vector_id == b.vector_id
            and a.method == b.method and a.text_alpha == b.text_alpha
            and a.episodes_explained == b.episodes_explained
            and a.episodes_rated == b.episodes_rated)


def split_by_query(ratings: list[Rating], train_fraction: float, seed: int):
    """Seeded split of a user's ratings into train and held-out parts, by query, so a
    held-out pair's query was never seen in training."""
    groups: dict[str, list[Rating]] = {}
    for r in ratings:
        groups.setdefault(r.query, []).append(r)
    keys = sorted(groups)
    random.Random(seed).shuffle(keys)
    n_train = max(1, int(round(train_fraction * len(keys))))
    train = [r for k in keys[:n_train] for r in groups[k]]
    test_groups = [groups[k] for k in keys[n_train:]]
    return train, test_groups


def validate(state: CalibratorState, lock, bus: Bus, req: ValidateRequest,
             ratings: list[Rating]) -> ValidateReply:
    train, test_groups = split_by_query(ratings, req.train_fraction, req.seed)
    with lock:
        res = state.alpha(req.user_id, req.concept, ratings=train)
    pairs = [(g[0].query, liked.continuation, disliked.continuation)
             for g in test_groups
             for liked in g if liked.weight > 0
             for disliked in g if disliked.weight < 0]
    if not pairs:
        raise ServiceError("no_pairs", "no held-out query has both a liked and a disliked "
                           "continuation")
    details = []
    for query, liked, disliked in pairs:
        margins = []
        for alpha in (res.alpha, 0.0):
            steering = Steering(alpha={req.concept: alpha}) if alpha else Steering()
            try:
                reply = bus.request(KEY_CHOOSE, ChooseRequest(
                    prompt=query, options=[" " + liked.strip(), " " + disliked.strip()],
                    steering=steering), ChooseReply, timeout=300)
            except (Unavailable, RequestFailed, TimeoutError) as e:
                raise ServiceError("llm_unavailable", f"llm_steer: {e}") from None
            s = {o.option.strip(): o.mean_logprob for o in reply.scores}
            margins.append(s[liked.strip()] - s[disliked.strip()])
        details.append(HeldOutPair(query=query, liked=liked, disliked=disliked,
                                   margin_alpha=margins[0], margin_zero=margins[1]))
    ma = np.array([d.margin_alpha for d in details])
    mz = np.array([d.margin_zero for d in details])
    return ValidateReply(
        user_id=req.user_id, concept=req.concept, n_train=len(train),
        n_test=sum(len(g) for g in test_groups), alpha=res.alpha, relevant=res.relevant,
        pairs=len(details), prefer_liked_at_alpha=float((ma > 0).mean()),
        prefer_liked_at_zero=float((mz > 0).mean()), mean_margin_alpha=float(ma.mean()),
        mean_margin_zero=float(mz.mean()), seed=req.seed, details=details)
