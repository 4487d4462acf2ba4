"""The calibrator: each user's alpha per concept, learned from their ratings.

One loop owns the state (``_run``): on start it replays the event log, asks llm_steer
for the current vectors, publishes AlphaUpdated where alpha changed and starts answering,
then applies live events as they come. It holds nothing that the log can't rebuild.

Projections (recorded as ProjectionsComputed, so the next replay needs no model) come
two ways. A live rating of an episode is projected at once. Imported ratings, and
whatever a new vector or a restart left unprojected, wait in a backlog that the loop
drains in batches (every concept from one forward pass per text) while no episode runs
and no live event waits, so a bulk import never holds up ``ask`` or ``rate``.
"""
from __future__ import annotations

import logging
import queue
import random
import threading
import time
from collections import OrderedDict, deque
from typing import NamedTuple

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
    ReferenceCurveComputed,
    SteeringVectorTrained,
    TaskRequested,
    derived_id,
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
from services.calibrator.alpha import AlphaResult
from services.calibrator.episode_alpha import DEFAULT_GRID
from services.calibrator.reference import load_references
from services.calibrator.settings import CalibratorSettings
from services.calibrator.state import CalibratorState, Rating
from spine.bus import Bus
from spine.errors import RequestFailed, ServiceError, Unavailable

log = logging.getLogger("steerposer.calibrator")
SERVICE = "calibrator"
REPLAYED_TYPES: list[type[EventBase]] = [
    TaskRequested, EpisodeClosed, RatingSubmitted, ProjectionsComputed, DecisionCurveComputed,
    ReferenceCurveComputed, SteeringVectorTrained, AlphaUpdated]


class CalibratorService:
    def __init__(self, bus: Bus, settings: CalibratorSettings | None = None):
        self.bus = bus
        self.settings = settings or CalibratorSettings()
        self.state = CalibratorState(eps=self.settings.eps,
                                     min_separation=self.settings.min_separation,
                                     min_each=self.settings.min_each,
                                     layer_override=self.settings.explicit_layers())
        self.state.references, problems = load_references(self.settings.references_path())
        for problem in problems:
            log.warning("calibrator: reference not used: %s", problem)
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
        #: concepts whose recorded reference curve this process has checked with the planner
        self._verified_refs: set[str] = set()
        #: ratings fully taken in: applied, and the alpha they changed published
        self._absorbed: set[str] = set()
        #: episode id -> [(deadline, rating)]: live ratings that came before their episode
        # by episode id (a rating that waits for its episode names one)
        self._parked: dict[str | None, list[tuple[float, RatingSubmitted]]] = {}
        #: rating event ids waiting for projections, oldest first (imports, and what a
        #: new vector or a restart left unprojected)
        self._backlog: OrderedDict[str, None] = OrderedDict()
        #: episodes asked for and not closed yet -> when asked (monotonic): the backlog
        #: waits while one runs, so an import does not slow the robot down
        self._running: dict[str, float] = {}
        self._planner_check_at = 0.0
        #: closed episodes whose curves are still to be computed ahead of a rating, the
        #: newest last: computed one at a time while no episode runs and nothing is
        #: queued, newest first (the likeliest to be rated next). A rating computes its
        #: own episode's curve at once, so it never waits behind these. Bounded: the
        #: oldest drop out first.
        self._eager: deque[EpisodeClosed] = deque(
            maxlen=self.settings.eager_curves_max)
        #: alphas and ratings that backlog batches changed, published at most every
        #: ``publish_interval`` seconds (each alpha is a pass over the user's ratings)
        self._dirty: set[tuple[str, str]] = set()
        self._dirty_ratings: list[str] = []
        self._published_at = 0.0

    # -- life cycle ----------------------------------------------------------------
    def start(self) -> CalibratorService:
        # subscribe before replaying so nothing falls between the two; the state
        # ignores what it has already seen
        self.bus.subscribe(REPLAYED_TYPES, self.inbox.put)
        self._thread.start()
        self.bus.serve(KEY_ALPHA, AlphaRequest, self._alpha)
        self.bus.serve(KEY_VALIDATE, ValidateRequest, self._validate)
        return self

    def stop(self) -> None:
        self._stop.set()
        self.bus.cancel_requests()  # a projection or curve in flight: retried at next start
        self._thread.join(timeout=10)

    def _run(self) -> None:
        self.replay()
        self.refresh_vectors()
        self.enqueue_missing()
        self.fill_curves(wait=self.settings.planner_wait_seconds)
        self.fill_reference_curves()
        self.publish_changed({(u, c) for u in self.state.user_ratings for c in self.state.vectors})
        self.bus.declare_alive(SERVICE)
        self.ready.set()
        log.info("calibrator ready: %d users, %d ratings (%d waiting for projections), "
                 "concepts %s", len(self.state.user_ratings), len(self.state.ratings),
                 len(self._backlog), sorted(self.state.vectors))
        while not self._stop.is_set():
            self.step()

    def step(self) -> None:
        """One turn of the loop: every queued live event, else one backlog batch, else
        wait a little for an event (and retry what failed)."""
        handled = 0
        while handled < 10_000:     # a flood still lets the backlog and publishing run
            try:
                event = self.inbox.get_nowait() if handled else self.inbox.get(
                    timeout=0.0 if self._backlog_due() or self._eager_due() else 0.2)
            except queue.Empty:
                break
            handled += 1
            try:
                self.handle_live(event)
            except Exception:
                log.exception("calibrator: failed on %s %s", event.type, event.event_id)
        self._expire_parked()  # also under a steady stream, not only when idle
        if self._backlog_due():
            try:
                self.drain_backlog(self.settings.project_batch)
            except Exception:
                log.exception("calibrator: a backlog batch failed")
        elif not handled and self._eager_due():
            event = self._eager.pop()
            try:
                self.precompute_curves(event)
            except Exception:
                log.exception("calibrator: the curve of %s failed", event.episode_id)
        elif not handled:
            self._retry_missing_curves()
        self._publish_dirty(force=not self._backlog)

    # -- replay ----------------------------------------------------------------------
    def replay(self) -> int:
        if not self.bus.wait_alive("event_log", timeout=60):
            log.warning("calibrator: event_log not alive; starting from nothing")
            return 0
        req = ReplayRequest(types=[t.model_fields["type"].default for t in REPLAYED_TYPES])
        n = 0
        # The log's order is the order events reached it, which is not always the order
        # they happened: publishers that retransmit to a restarted event_log send what it
        # missed in any order, so a rating can be stored before its episode's events.
        # Such a rating is applied again once the whole log is in (live, it is parked).
        before_episode: list[EventBase] = []
        for chunk in self.bus.request_stream(REPLAY_KEY, req, ReplayChunk, timeout=300):
            with self.lock:
                for raw in chunk.events:
                    event = parse_event(raw)
                    _, rejected = self.state.apply(event)
                    if rejected is not None and rejected.code == "unknown_episode":
                        self.state.seen.discard(event.event_id)
                        before_episode.append(event)
                    n += 1
        with self.lock:
            for event in before_episode:
                self.state.apply(event)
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

    def enqueue_missing(self, concepts: list[str] | None = None) -> int:
        """Put every active rating that lacks projections for a current vector (of
        ``concepts``) in the backlog. Returns how many are waiting now."""
        with self.lock:
            for concept in concepts or sorted(self.state.vectors):
                for r in self.state.missing_projections(concept):
                    self._backlog[r.event_id] = None
        return len(self._backlog)

    def pending(self, user: str) -> int:
        """The user's ratings still waiting for projections (not in their alpha yet)."""
        with self.lock:
            ratings = self.state.ratings
            return sum(1 for eid in self._backlog
                       if (r := ratings.get(eid)) is not None and r.user_id == user)

    def _backlog_due(self) -> bool:
        """Drain the backlog now? Not while an episode runs (the robot comes first; an
        episode not closed after ``episode_pause_seconds`` no longer holds it up), nor
        while llm_steer is being waited for."""
        if not self._backlog or time.monotonic() < self._llm_retry_at:
            return False
        return not self._episode_running()

    def _eager_due(self) -> bool:
        """Compute a closed episode's curve ahead of its rating now? Not while an episode
        runs (its decision would wait for the curve), nor while the planner does not
        answer."""
        if not self._eager or time.monotonic() < self._planner_retry_at:
            return False
        return not self._episode_running()

    def _episode_running(self) -> bool:
        """Does an episode run (asked for, not closed, for under ``episode_pause_seconds``,
        and a planner alive to run it)?"""
        now = time.monotonic()
        for episode, started in list(self._running.items()):
            if now - started > self.settings.episode_pause_seconds:
                del self._running[episode]
        if self._running and now >= self._planner_check_at:
            # a task no planner runs (the planner is down) must not hold imports up
            self._planner_check_at = now + 5.0
            if not self.bus.is_alive("planner", timeout=0.5):
                self._running.clear()
        return bool(self._running)

    def drain_backlog(self, batch: int) -> int:
        """Project the next ``batch`` ratings of the backlog for every concept that
        lacks them, in one request. Returns how many left the backlog."""
        with self.lock:
            ratings: list[Rating] = []
            while self._backlog and len(ratings) < batch:
                eid, _ = self._backlog.popitem(last=False)
                r = self.state.ratings.get(eid)
                if r is not None and self._missing_concepts([r]):
                    ratings.append(r)
        if not ratings:
            return 0
        if not self.project_and_apply(ratings):
            self._requeue_first(ratings)  # llm_steer is out
            return 0
        return len(ratings)

    def _requeue_first(self, ratings: list[Rating]) -> None:
        """Back to the front of the backlog, in order: next when llm_steer answers."""
        with self.lock:
            for r in reversed(ratings):
                self._backlog[r.event_id] = None
                self._backlog.move_to_end(r.event_id, last=False)

    def _missing_concepts(self, ratings: list[Rating]) -> list[str]:
        # only the concepts a rating is about: one that names its concept is not
        # projected on the others
        return [c for c, vec in sorted(self.state.vectors.items())
                if any(self.state.about(r, c)
                       and (r.event_id, c, vec.vector_id) not in self.state.projections
                       for r in ratings)]

    def project_and_apply(self, ratings: list[Rating]) -> bool:
        """Projections of ``ratings`` for every concept that lacks them, applied,
        published, and their alphas marked for publishing. False: llm_steer is out."""
        with self.lock:
            concepts = self._missing_concepts(ratings)
        if not concepts:
            return True
        events = self._project(ratings, concepts)
        if events is None:
            return False
        with self.lock:
            fresh = [ev for ev in events
                     if (ev.rating_event_id, ev.concept, ev.vector_id)
                     not in self.state.projections]
            for ev in fresh:
                self._dirty |= self.state.apply(ev)[0]
        for ev in fresh:
            self.bus.publish(ev)
        self._dirty_ratings.extend(r.event_id for r in ratings)
        return True

    def _publish_dirty(self, force: bool = False) -> None:
        if not self._dirty and not self._dirty_ratings:
            return
        now = time.monotonic()
        if not force and now - self._published_at < self.settings.publish_interval:
            return
        dirty, self._dirty = self._dirty, set()
        absorbed, self._dirty_ratings = self._dirty_ratings, []
        self.publish_changed(dirty)
        self._absorbed.update(absorbed)
        self._published_at = time.monotonic()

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

    def _ask_curve(self, instruction: str, objects: list[str], concept: str, what: str
                   ) -> tuple[str, list[float], list[list[float]]] | None:
        """The planner's decision curve of ``instruction`` over ``objects``: (prompt id,
        alphas, per alpha each object's probability), or None while the planner does not
        answer (asked again after ``llm_retry_seconds``)."""
        if time.monotonic() < self._planner_retry_at:
            return None
        req = DecisionCurveRequest(instruction=instruction, objects=objects,
                                   concept=concept, alphas=list(DEFAULT_GRID))
        try:
            # one planner of the fleet answers (each serves it `complete`)
            reply = self.bus.request(KEY_DECISION_CURVE, req, DecisionCurveReply, timeout=300,
                                     one=True)
        except (Unavailable, RequestFailed, TimeoutError) as e:
            self._planner_retry_at = time.monotonic() + self.settings.llm_retry_seconds
            log.warning("calibrator: no %s from the planner (%s); asking again in %gs",
                        what, e, self.settings.llm_retry_seconds)
            return None
        self._planner_retry_at = 0.0
        return reply.prompt_id, reply.alphas, [[round(p.get(o, 0.0), 6) for o in objects]
                                               for p in reply.probabilities]

    def _curve(self, episode_id: str, info, concept: str) -> DecisionCurveComputed | None:
        with self.lock:
            vec = self.state.vectors[concept]
        got = self._ask_curve(info.instruction, list(info.objects), concept, "decision curve")
        if got is None:
            return None
        prompt_id, alphas, probabilities = got
        return DecisionCurveComputed(
            source=SERVICE, episode_id=episode_id, user_id=info.user_id, concept=concept,
            vector_id=vec.vector_id, prompt_id=prompt_id, alphas=alphas,
            objects=list(info.objects), probabilities=probabilities)

    def fill_reference_curves(self, concepts: list[str] | None = None) -> int:
        """Ask the planner for the decision curve of each concept's reference (reference.py)
        where the log has none for the current vector and reference file."""
        done = 0
        for concept in concepts or sorted(self.state.references):
            with self.lock:
                ref, vec = self.state.references.get(concept), self.state.vectors.get(concept)
                recorded = self.state.reference_curve(concept)
                if ref is None or vec is None or (recorded and concept in self._verified_refs):
                    continue
            objects = list(ref.levels)
            got = self._ask_curve(ref.instruction, objects, concept,
                                  f"reference curve for {concept}")
            if got is None:
                return done
            prompt_id, alphas, probabilities = got
            # once per start, a recorded curve is checked against the planner's decision as
            # it is now (its prompt id names the prompt and the scoring's weights) and the
            # search's grid: a curve from before a change of either is another decision's
            self._verified_refs.add(concept)
            if recorded is not None and recorded.prompt_id == prompt_id \
                    and list(recorded.alphas) == list(alphas):
                continue
            ev = ReferenceCurveComputed(
                source=SERVICE, concept=concept, vector_id=vec.vector_id, prompt_id=prompt_id,
                reference_id=ref.reference_id, instruction=ref.instruction, objects=objects,
                levels=[ref.levels[o] for o in objects], alphas=alphas,
                probabilities=probabilities)
            with self.lock:
                self._dirty |= self.state.apply(ev)[0]
            self.bus.publish(ev)
            done += 1
        return done

    def _retry_missing_curves(self) -> None:
        if not self._planner_retry_at or time.monotonic() < self._planner_retry_at:
            return
        self._planner_retry_at = 0.0
        if self.fill_curves() + self.fill_reference_curves():
            self._dirty |= {(u, c) for u in self.state.user_ratings for c in self.state.vectors}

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

    def _project(self, ratings: list[Rating], concepts: list[str]
                 ) -> list[ProjectionsComputed] | None:
        """Projections of every rating for every concept, from one request. None:
        llm_steer did not answer (asked again after ``llm_retry_seconds``). A rating
        llm_steer refuses (too long, say) is reported with an ErrorRaised and skipped,
        so it cannot hold up the others."""
        if time.monotonic() < self._llm_retry_at:
            return None
        req = ProjectRequest(items=[ProjectItem(query=r.query, continuation=r.continuation)
                                    for r in ratings], concepts=concepts)
        try:
            reply = self.bus.request(KEY_PROJECT, req, ProjectReply, timeout=600)
        except RequestFailed as e:
            if len(ratings) > 1:  # find the one it refuses
                out: list[ProjectionsComputed] = []
                for r in ratings:
                    one = self._project([r], concepts)
                    if one is None:
                        return None
                    out.extend(one)
                return out
            # Its id follows from the rating: a restart that tries the rating again and
            # fails the same way reports it once.
            self.bus.publish(ErrorRaised(
                event_id=derived_id(SERVICE, "projection_failed", ratings[0].event_id),
                source=SERVICE, code="projection_failed",
                message=f"llm_steer cannot project this rating: {e.code}: {e.message}",
                user_id=ratings[0].user_id, episode_id=ratings[0].episode_id,
                offending_event_id=ratings[0].event_id))
            log.warning("calibrator: rating %s not projected: %s", ratings[0].event_id, e)
            return []
        except (Unavailable, TimeoutError) as e:
            self._llm_retry_at = time.monotonic() + self.settings.llm_retry_seconds
            log.warning("calibrator: no projections from llm_steer (%s); asking again in "
                        "%gs", e, self.settings.llm_retry_seconds)
            return None
        self._llm_retry_at = 0.0
        out = []
        for r, item in zip(ratings, reply.items):
            for cp in item.projections:
                out.append(ProjectionsComputed.from_layers(
                    cp.layers, source=SERVICE, user_id=r.user_id, rating_event_id=r.event_id,
                    concept=cp.concept, vector_id=cp.vector_id))
        return out

    # -- alpha -----------------------------------------------------------------------
    def alpha_event(self, user: str, concept: str) -> AlphaUpdated | None:
        """The user's alpha for the concept, from the best evidence there is:

        1. rated episodes: the episode search, with the texts' alpha as its prior;
        2. rated texts, relevant to the concept, and the concept's reference curve known:
           the alpha at which the decision picks the reference object of the user's level
           (reference.py);
        3. else the paper's formula (0 when irrelevant, with the reason).
        """
        with self.lock:
            res = self.state.alpha(user, concept)
            if res is None:
                return None
            vec = self.state.vectors[concept]
            by_level = self.state.level_alpha(concept, res.level) if res.relevant else None
            prior = by_level[1].alpha if by_level else (res.alpha if res.relevant else 0.0)
            episodes = self.state.episode_alpha(user, concept, prior)
        text_alpha = round(res.alpha, 6)
        common = dict(source=SERVICE, user_id=user, concept=concept, layers=res.layers,
                      n_ratings=res.n_ratings, vector_id=vec.vector_id, text_alpha=text_alpha,
                      text_level=None if res.level is None else round(res.level, 4),
                      reference_object=by_level[0] if by_level else None)
        if episodes is not None:
            return AlphaUpdated(**common, alpha=round(episodes.alpha, 6), relevant=True,
                                method="episodes", episodes_explained=episodes.explained,
                                episodes_rated=episodes.rated,
                                out_of_reach=list(episodes.out_of_reach),
                                all_disliked=list(episodes.all_disliked))
        if by_level is not None:
            return AlphaUpdated(**common, alpha=round(by_level[1].alpha, 6), relevant=True,
                                method="text_level")
        return AlphaUpdated(**common, alpha=text_alpha, relevant=res.relevant,
                            method="texts", reason=res.reason or None)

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
                    event_id=derived_id(SERVICE, rejected.code, event.event_id),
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
        fresh = event.event_id not in self.state.seen
        with self.lock:
            changed, _ = self.state.apply(event)
        if (fresh and isinstance(event, TaskRequested)
                and event.episode_id not in self.state.closed):
            # (its EpisodeClosed can overtake it: deliveries are per event type)
            self._running[event.episode_id] = time.monotonic()
        if isinstance(event, EpisodeClosed):
            self._running.pop(event.episode_id, None)
            if self.settings.eager_curves:
                self._eager.append(event)
        if isinstance(event, (TaskRequested, EpisodeClosed)):
            # after a TaskRequested a rating may still wait for its EpisodeClosed
            for _, waiting in self._parked.pop(event.episode_id, []):
                self.handle_live(waiting, parked=isinstance(event, EpisodeClosed))
        if isinstance(event, SteeringVectorTrained):
            self.refresh_vectors()
            self.enqueue_missing([event.concept])
            self.fill_curves([event.concept])
            self.fill_reference_curves([event.concept])
        elif isinstance(event, RatingSubmitted):
            rating = self.state.ratings.get(event.event_id)
            if rating is not None and rating.origin == "import":
                # Imports wait in the backlog: projected in batches when the robot is
                # idle; the rating is absorbed once its alpha is published.
                self._backlog[rating.event_id] = None
                return
            if rating is not None:
                # A live rating of an episode: now, in one request for every concept
                # (or at the front of the backlog while llm_steer is out).
                if not self.project_and_apply([rating]):
                    self._requeue_first([rating])
                self.fill_curves(among=[rating])
            self._dirty |= changed
            self._dirty_ratings.append(event.event_id)
            self._publish_dirty(force=True)
            return
        self.publish_changed(changed)

    # -- queryables ------------------------------------------------------------------
    def _alpha(self, req: AlphaRequest) -> AlphaReply:
        if not self.ready.wait(timeout=5):
            raise ServiceError("starting", "the calibrator is still replaying the log")
        with self.lock:
            if not self.state.known_user(req.user_id):
                if req.rating_event_id is not None:
                    # the asker's own rating (a new user's first) has not reached us yet:
                    # not applied, rather than an unknown user
                    return AlphaReply(user_id=req.user_id, alphas=[], rating_applied=False,
                                      pending=0)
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
        return AlphaReply(user_id=req.user_id, alphas=alphas, rating_applied=applied,
                          pending=self.pending(req.user_id))

    def _validate(self, req: ValidateRequest) -> ValidateReply:
        if not self.ready.wait(timeout=5):
            raise ServiceError("starting", "the calibrator is still replaying the log")
        with self.lock:
            if not self.state.known_user(req.user_id):
                raise ServiceError("unknown_user", f"no ratings for user {req.user_id!r}")
            if req.concept not in self.state.vectors:
                raise ServiceError("unknown_concept", f"no vector for {req.concept!r}")
            split = split_by_query(self.state.active_ratings(req.user_id), req.train_fraction,
                                   req.seed)
            trained = self.state.alpha(req.user_id, req.concept, ratings=split.train)
        if trained is None:  # the vector went away since the request was checked
            raise ServiceError("unknown_concept", f"no vector for {req.concept!r}")
        return validate(self.bus, req, split, trained)


def _same_alpha(a: AlphaUpdated, b: AlphaUpdated) -> bool:
    return (abs(a.alpha - b.alpha) < 1e-6 and a.n_ratings == b.n_ratings
            and a.relevant == b.relevant and a.vector_id == b.vector_id
            and a.method == b.method and a.text_alpha == b.text_alpha
            and a.episodes_explained == b.episodes_explained
            and a.episodes_rated == b.episodes_rated and a.out_of_reach == b.out_of_reach
            and a.all_disliked == b.all_disliked
            and a.text_level == b.text_level and a.reference_object == b.reference_object)


class HeldOutSplit(NamedTuple):
    """A user's ratings split by query: the training part, and the held-out ratings
    grouped by their query (a held-out query was never seen in training)."""

    train: list[Rating]
    test_groups: list[list[Rating]]


def split_by_query(ratings: list[Rating], train_fraction: float, seed: int) -> HeldOutSplit:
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
    return HeldOutSplit(train, test_groups)


def validate(bus: Bus, req: ValidateRequest, split: HeldOutSplit,
             res: AlphaResult) -> ValidateReply:
    """The held-out check of ``res`` (the alpha of ``split.train``): on every held-out
    query with a liked and a disliked continuation, does the steered model prefer the
    liked one more often than the unsteered one? Asks llm_steer over ``bus``."""
    train, test_groups = split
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
