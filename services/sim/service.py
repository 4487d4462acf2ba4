"""One robot's sim behind the bus: ``steerposer/robots/<robot>/sim/{reset,observe,execute,
close_episode}`` and OutcomeRecorded (with the robot's id).

All the behaviour is in :class:`~services.sim.world.SimWorld`; this module only maps
requests to it, its :class:`~services.sim.world.SimError` to clean error replies, and
publishes an :class:`~schemas.events.OutcomeRecorded` for every executed trajectory.
``close_episode`` finishes the episode's recording (the planner calls it before it
publishes EpisodeClosed, so the file is complete when ``ask`` prints it). On stop, the
request in progress ends, later ones are refused (but ``close_episode``), and the open
recording is finished.
"""
from __future__ import annotations

import logging
import threading
from contextlib import contextmanager

from schemas.events import DEFAULT_ROBOT, OutcomeRecorded
from schemas.sim import (
    CloseEpisodeReply,
    CloseEpisodeRequest,
    ExecuteReply,
    ExecuteRequest,
    ObserveReply,
    ObserveRequest,
    ResetReply,
    ResetRequest,
    sim_keys,
)
from services.sim.scene import is_scene_name
from services.sim.world import SimError, SimWorld
from spine.bus import Bus
from spine.errors import ServiceError

log = logging.getLogger("steerposer.sim")

SERVICE = "sim"


class SimService:
    def __init__(self, bus: Bus, world: SimWorld, robot_id: str = DEFAULT_ROBOT):
        self.bus = bus
        self.world = world
        self.robot_id = robot_id
        self.keys = sim_keys(robot_id)
        # One PyBullet world, four queryables with their own worker threads.
        self._lock = threading.Lock()
        self._stopped = False

    def register(self) -> None:
        self.bus.serve(self.keys.reset, ResetRequest, self.reset)
        self.bus.serve(self.keys.observe, ObserveRequest, self.observe)
        self.bus.serve(self.keys.execute, ExecuteRequest, self.execute)
        self.bus.serve(self.keys.close_episode, CloseEpisodeRequest, self.close_episode)

    def stop(self, timeout: float = 10.0) -> None:
        """Let the request in progress finish (at most ``timeout`` s), refuse the rest, and
        finish the open recording; the world is closed after the bus (``__main__``)."""
        got = self._lock.acquire(timeout=timeout)
        try:
            self._stopped = True
            if got and self.world.recordings is not None:
                self.world.recordings.close()
        finally:
            if got:
                self._lock.release()

    @contextmanager
    def _world(self):
        """The world, one request at a time; refused once the service is stopping."""
        with self._lock:
            if self._stopped:
                raise ServiceError("stopping", "the sim is stopping")
            with _as_service_errors():
                yield self.world

    def close_episode(self, request: CloseEpisodeRequest) -> CloseEpisodeReply:
        # also while stopping: it only finishes (or names) a recording
        with self._lock, _as_service_errors():
            path = self.world.close_episode(request.episode_id)
        return CloseEpisodeReply(episode_id=request.episode_id, recording=path)

    def reset(self, request: ResetRequest) -> ResetReply:
        if request.scene is not None and not is_scene_name(request.scene):
            # A path would let any bus client make the service read its files.
            raise ServiceError("invalid_scene", f"over the bus a scene is a name, not a path "
                               f"({request.scene!r}); put scene files in "
                               f"{self.world.settings.common.data_dir / 'scenes'}/")
        with self._world() as world:
            return world.reset(request.seed, request.scene, request.episode_id)

    def observe(self, request: ObserveRequest) -> ObserveReply:
        with self._world() as world:
            return world.observe(request.names, max_points=request.max_points,
                                 include_occupancy=request.include_occupancy,
                                 episode_id=request.episode_id)

    def execute(self, request: ExecuteRequest) -> ExecuteReply:
        with self._world() as world:
            reply = world.execute(request.waypoints, episode_id=request.episode_id)
        event = OutcomeRecorded(
            source=SERVICE, episode_id=request.episode_id, user_id=request.user_id,
            robot_id=self.robot_id, completed=reply.completed, grasped_object=reply.grasped_object,
            lifted=reply.lifted, reason=reply.reason, failure=reply.failure,
            sim_seconds=reply.sim_seconds, released_object=reply.released_object,
            placed_in=reply.placed_in)
        self.bus.publish(event)
        reply.outcome_event_id = event.event_id
        log.info("episode %s: completed=%s grasped=%s lifted=%s %s", request.episode_id,
                 reply.completed, reply.grasped_object, reply.lifted, reply.reason or "")
        return reply


@contextmanager
def _as_service_errors():
    """Turn a SimError into the bus's clean error reply (code + message)."""
    try:
        yield
    except SimError as e:
        raise ServiceError(e.code, e.message) from None
