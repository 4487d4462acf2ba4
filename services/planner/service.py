"""One robot's planner behind the bus: TaskRequested in; LMP events, plans and EpisodeClosed
out. Each robot (``STEERPOSER_ROBOT_ID``) has its own planner and sim.

- subscribes to TaskRequested and takes those for its robot (``robot_id``; one episode at
  a time, in arrival order; a task whose episode id was already run is ignored, since a
  durable publisher may deliver twice);
- answers ``steerposer/robots/<robot>/planner/state``: the episode running, the queue;
- subscribes to AlphaUpdated and, at start, replays them from the event log
  (``steerposer/log/replay``), so each user's current alpha is known; a task's
  ``alpha_override`` wins over it;
- reaches llm_steer (``steerposer/llm/{generate,choose}``) and its robot's sim
  (``steerposer/robots/<robot>/sim/{reset,observe,execute}``) by request/reply; a sim
  that stops answering closes the episode as ``robot_lost``, with the reason;
- serves ``steerposer/planner/decision_curve`` as one of possibly several planners (the
  calibrator asks any one);
- publishes LmpCodeGenerated per LMP call, TrajectoryPlanned per execute call and
  EpisodeClosed per episode; a task that cannot be run at all gets an ErrorRaised.

Stopping (:meth:`PlannerService.stop`, on SIGINT/SIGTERM): no new episode starts (a task
that arrives or waits is closed at once as ``interrupted``); the running one has its model
calls cancelled and ends at its next step, closed as ``interrupted`` ("the planner is
stopping"), or the planner closes it so itself after ``stop_seconds`` (an episode that is
already finishing its recordings and its close gets up to ``FINISH_SECONDS`` more).
``__main__`` then flushes until the event log has acknowledged every EpisodeClosed, and
closes the bus.
"""
from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections import OrderedDict

from schemas.events import (
    DEFAULT_ROBOT,
    AlphaUpdated,
    EpisodeClosed,
    ErrorRaised,
    EventBase,
    TaskRequested,
    derived_id,
    parse_event,
)
from schemas.llm import Steering
from schemas.log import QUERY_KEY, REPLAY_KEY, QueryReply, QueryRequest, ReplayChunk, ReplayRequest
from schemas.planner import (
    KEY_DECISION_CURVE,
    DecisionCurveReply,
    DecisionCurveRequest,
    PlannerState,
    PlannerStateRequest,
    planner_state_key,
)
from services.planner.alpha_book import AlphaBook
from services.planner.decision import DecisionScoring
from services.planner.episode import STOPPING_REASON, EpisodeOptions, EpisodeRunner
from services.planner.llm_client import BusLanguageModel
from services.planner.lmps import WARM_CALLS, LmpRuntime
from services.planner.program_store import ProgramStore
from services.planner.recording import recorder_factory
from services.planner.sandbox import SandboxLimits
from services.planner.settings import PlannerSettings
from services.planner.world_client import BusWorld

log = logging.getLogger("steerposer.planner")
SERVICE = "planner"
#: llm_steer's keys: the requests a stop cancels (a generation can take a minute)
LLM_KEYS = "steerposer/llm/"
#: How much longer a stop waits for an episode already past its model calls and sandbox
#: (finishing its Rerun files and its EpisodeClosed) once ``stop_seconds`` are up.
FINISH_SECONDS = 30.0
#: The reason of an episode a planner before this one left open (:meth:`close_orphans`).
#: Rows per llm_steer request of a calibrator's decision curve: one decision's worth
#: (3 steerings x 4 orders). A curve of 17 alphas was one request of ~70 rows, which
#: kept a robot's decision waiting ~10 s on a 2-core CPU without AMX.
CURVE_ROWS_PER_REQUEST = 12
ORPHAN_REASON = "the planner stopped before this episode ended (closed when it started again)"


def episode_options(settings: PlannerSettings) -> EpisodeOptions:
    return EpisodeOptions(
        steering_mode=settings.steering_mode, extra_steered=frozenset(settings.extra_steered),
        layers=tuple(settings.layers) or None, default_scene=settings.default_scene,
        sandbox=SandboxLimits(cpu_seconds=settings.sandbox_cpu_seconds,
                              memory_bytes=settings.sandbox_memory_mb << 20,
                              wall_seconds=settings.sandbox_wall_seconds))


class PlannerService:
    def __init__(self, bus, settings: PlannerSettings | None = None, serve_url: str | None = None):
        self.bus = bus
        self.settings = settings or PlannerSettings()
        self.robot_id = self.settings.common.robot_id
        self.alphas = AlphaBook()
        self.runtime = LmpRuntime(BusLanguageModel(bus, timeout=self.settings.llm_timeout,
                                                   requester=f"planner-{self.robot_id}",
                                                   retry_lost=self.settings.llm_retry_lost),
                                  lmp_cache=self.settings.lmp_cache,
                                  order_examples=self.settings.order_examples,
                                  decision_style=self.settings.decision_style,
                                  decision_scoring=DecisionScoring(
                                      debias_order=self.settings.decision_debias_order,
                                      rotations=self.settings.decision_rotations or None,
                                      calibration=self.settings.decision_calibration,
                                      contrast=self.settings.decision_contrast,
                                      antisymmetric=self.settings.decision_antisymmetric,
                                      gain=self.settings.decision_gain),
                                  store=(ProgramStore(self.settings.program_store_dir())
                                         if self.settings.lmp_cache_persist else None))
        # the calibrator's curves wait their own turn in llm_steer's batches, not this
        # robot's, and go in pieces, so this robot's decision waits one piece at most
        self.curve_scorer = dataclasses.replace(
            self.runtime.decision_scorer, max_rows=CURVE_ROWS_PER_REQUEST,
            llm=BusLanguageModel(bus, timeout=self.settings.llm_timeout, requester="calibrator",
                                 retry_lost=self.settings.llm_retry_lost))
        self.world = BusWorld(bus, timeout=self.settings.sim_timeout, robot_id=self.robot_id)
        factory = (recorder_factory(self.settings.common.data_dir, serve_url, self.robot_id)
                   if self.settings.record else None)
        self.runner = EpisodeRunner(self.runtime, self.world, self._publish,
                                    episode_options(self.settings), factory)
        self._tasks: queue.Queue[TaskRequested | None] = queue.Queue()
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._worker: threading.Thread | None = None
        self._stopping = threading.Event()
        #: the task being run, and the episodes closed (by the runner, or for it by stop)
        self._current: TaskRequested | None = None
        self._current_since = 0.0
        self._episodes_closed = 0
        self._closed: OrderedDict[str, None] = OrderedDict()
        self._close_lock = threading.Lock()

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        self.bus.subscribe([AlphaUpdated], self.alphas.update)
        self.bus.subscribe([TaskRequested], self._enqueue)
        # complete: one planner of the fleet answers a calibrator's request, not each one
        self.bus.serve(KEY_DECISION_CURVE, DecisionCurveRequest, self.decision_curve,
                       complete=True)
        self.bus.serve(planner_state_key(self.robot_id), PlannerStateRequest, self.state)
        self.replay_alphas()
        self.close_orphans()
        self._worker = threading.Thread(target=self._work, name="planner-episodes", daemon=True)
        self._worker.start()
        if self.settings.warm_up:
            threading.Thread(target=self.warm_up, name="planner-warm-up", daemon=True).start()

    def warm_up(self, wait: float = 600.0) -> int:
        """Compute the prefixes a first episode needs in llm_steer (once it is up), beside
        whatever runs meanwhile; how many were. Failures only cost the first ask's speed."""
        if not self.bus.wait_alive("llm_steer", timeout=wait):
            return 0
        started, done = time.monotonic(), 0
        for lmp, query in WARM_CALLS:
            if self._stopping.is_set():
                break
            try:
                self.runtime.warm_prefix(lmp, query)
                done += 1
            except Exception as e:       # llm_steer went away, a stop cancelled it
                log.info("planner: warm-up of %s stopped: %s", lmp, e)
                break
        log.info("planner: %d of %d few-shot prefixes computed in llm_steer in %.1f s",
                 done, len(WARM_CALLS), time.monotonic() - started)
        return done

    def stop(self, timeout: float | None = None) -> None:
        """Stop taking work; end the running episode (at most ``timeout`` s, default
        ``stop_seconds``) so that every task received has its EpisodeClosed published."""
        timeout = self.settings.stop_seconds if timeout is None else timeout
        self._stopping.set()
        self.runner.stopping.set()
        self.bus.cancel_requests(LLM_KEYS)  # sim calls are short: they finish
        self._tasks.put(None)
        if self._worker is not None:
            self._worker.join(timeout=timeout)
            if self._worker.is_alive() and self.runner.finishing.is_set():
                # past its model calls: it is finishing its recordings and its close, which
                # a loaded machine can take seconds over; closing it bare would lose them
                self._worker.join(timeout=FINISH_SECONDS)
        for task in [self._current, *self._drain()]:
            if task is not None:   # still running (a call that ignores cancelling) or queued
                self._close_interrupted(task)

    def state(self, _request: PlannerStateRequest | None = None) -> PlannerState:
        """What this robot's planner is doing (``steerposer status``, ``ask``'s free robot)."""
        task = self._current
        return PlannerState(
            robot_id=self.robot_id, episode_id=task.episode_id if task else None,
            user_id=task.user_id if task else None,
            instruction=task.instruction if task else None,
            running_seconds=round(time.monotonic() - self._current_since, 2) if task else None,
            queued=self._tasks.qsize(), episodes_closed=self._episodes_closed)

    def _drain(self) -> list[TaskRequested]:
        left: list[TaskRequested] = []
        while True:
            try:
                task = self._tasks.get_nowait()
            except queue.Empty:
                return left
            if task is not None:
                left.append(task)

    def _publish(self, event: EventBase) -> None:
        """The runner's publish: at most one EpisodeClosed per episode, and nothing more for
        an episode that stop already closed on the runner's behalf."""
        episode = getattr(event, "episode_id", None)
        with self._close_lock:
            if episode in self._closed:
                return
            if isinstance(event, EpisodeClosed):
                self._mark_closed(event.episode_id)
        self.bus.publish(event)

    def _mark_closed(self, episode: str) -> None:
        self._closed[episode] = None
        while len(self._closed) > 1000:
            self._closed.popitem(last=False)

    def _close_interrupted(self, task: TaskRequested, reason: str = STOPPING_REASON,
                           event_id: str | None = None) -> bool:
        """Publish the task's ``interrupted`` EpisodeClosed (``event_id``: a fixed id
        instead of a fresh one) unless it is closed already; whether it was published."""
        with self._close_lock:
            if task.episode_id in self._closed:
                return False
            self._mark_closed(task.episode_id)
        closed = self.runner.interrupted(task, self.alpha_for(task), reason=reason,
                                         publish=False)
        if event_id is not None:
            closed = closed.model_copy(update={"event_id": event_id})
        self.bus.publish(closed)
        log.info("episode %s: interrupted (%s)", task.episode_id, reason)
        return True

    def _mark_seen(self, episode: str) -> bool:
        """Remember a task's episode (a durable publisher may deliver it twice); False if
        it was seen already."""
        if episode in self._seen:
            return False
        self._seen[episode] = None
        while len(self._seen) > 10_000:
            self._seen.popitem(last=False)
        return True

    def replay_alphas(self) -> int:
        """Read past AlphaUpdated events from the log; 0 if the log is not running."""
        count = 0
        try:
            for chunk in self.bus.request_stream(REPLAY_KEY, ReplayRequest(types=["alpha_updated"]),
                                                 ReplayChunk, timeout=30.0):
                for raw in chunk.events:
                    event = parse_event(raw)
                    if isinstance(event, AlphaUpdated):
                        self.alphas.update(event)
                        count += 1
        except Exception as e:  # no log yet: live updates still arrive
            log.warning("no alpha replay from the event log (%s); using live updates only", e)
        return count

    def close_orphans(self) -> int:
        """Close this robot's episodes that the log holds a TaskRequested of and no
        EpisodeClosed: a planner that died (killed, out of memory, the machine lost power)
        left them open. They are closed as ``interrupted``, not run: whoever asked has had
        their answer (`ask` said the planner went away) and does not expect the robot to
        move now. Runs after subscribing to tasks, so a task that arrives meanwhile is
        already ours (``_seen``) and is not taken for an orphan. 0 if the log is not
        running."""
        robot = self.robot_id   # ROBOT_ID_PATTERN: letters, digits, '-', '_' only
        sql = ("select t.payload from events t where t.type = 'task_requested' "
               f"and coalesce(t.payload->>'$.robot_id', '{DEFAULT_ROBOT}') = '{robot}' "
               "and not exists (select 1 from events c where c.type = 'episode_closed' "
               "and c.episode_id = t.episode_id) order by t.seq")
        try:
            reply = self.bus.request(QUERY_KEY, QueryRequest(sql=sql, max_rows=10_000),
                                     QueryReply, timeout=30.0)
        except Exception as e:  # no log yet: nothing to close from it
            log.warning("no check for episodes left open (%s)", e)
            return 0
        closed = 0
        for (payload,) in reply.rows:
            task = parse_event(payload)
            # one id per episode: two starts that both find it store one close
            if (isinstance(task, TaskRequested) and self._mark_seen(task.episode_id)
                    and self._close_interrupted(task, ORPHAN_REASON,
                                                derived_id(SERVICE, "orphan", task.episode_id))):
                closed += 1
        if closed:
            log.warning("closed %d episode(s) of robot %s that a planner before this one "
                        "left open (%s)", closed, robot, ORPHAN_REASON)
        return closed

    def decision_curve(self, req: DecisionCurveRequest) -> DecisionCurveReply:
        """What the decision LMP gives this request in this scene at each alpha."""
        started = time.perf_counter()
        layers = list(self.settings.layers) or None
        # a put-into episode's decision chose a receptacle, with its own prompt
        movable = self.runner.decision_contexts.movable_for(
            req.instruction, list(req.objects), req.task_kind, req.movable)
        template, prompt_id = self.runtime.decision_template(movable)
        curve = self.curve_scorer.curve(
            req.instruction.strip(), list(req.objects), req.concept, list(req.alphas),
            Steering(alpha=dict(req.base_alpha), layers=layers), template)
        return DecisionCurveReply(alphas=list(req.alphas), probabilities=curve,
                                  prompt_id=prompt_id,
                                  seconds=time.perf_counter() - started)

    # ------------------------------------------------------------------ episodes
    def _enqueue(self, task: TaskRequested) -> None:
        if task.robot_id != self.robot_id:   # another robot's (every planner hears every task)
            return
        if not self._mark_seen(task.episode_id):
            return
        if self._stopping.is_set():  # `ask` gets an answer rather than a timeout
            self._close_interrupted(task)
            return
        self._tasks.put(task)

    def alpha_for(self, task: TaskRequested) -> dict[str, float]:
        if task.alpha_override is not None:
            return dict(task.alpha_override)
        return self.alphas.alpha(task.user_id)

    def _work(self) -> None:
        while True:
            task = self._tasks.get()
            if task is None:
                return
            if self._stopping.is_set():
                self._close_interrupted(task)
                continue
            self._current_since = time.monotonic()
            self._current = task
            try:
                report = self.runner.run(task, self.alpha_for(task))
                closed = report.closed
                # where its seconds went: model calls, the sandbox child, path search, sim
                parts = ", ".join(f"{k} {v:.2f}" for k, v in report.timings.items()
                                  if k != "total")
                log.info("episode %s: %s, chose %s, grasped %s (%s) in %.1f s (%s)",
                         closed.episode_id, "success" if closed.success else "failure",
                         closed.chosen_object, closed.grasped_object,
                         closed.failure_mode or "-", closed.seconds, parts)
            except Exception as e:  # the runner closes episodes itself; this is a bug path
                log.exception("episode %s could not run", task.episode_id)
                self.bus.publish(ErrorRaised(source=SERVICE, code="episode_failed",
                                             message=f"{type(e).__name__}: {e}"[:4000],
                                             episode_id=task.episode_id, user_id=task.user_id,
                                             robot_id=task.robot_id,
                                             offending_event_id=task.event_id))
            finally:
                self._current = None
                self._episodes_closed += 1
