"""The sim behind the bus: ``steerposer/sim/{reset,observe,execute}`` and OutcomeRecorded.

All the behaviour is in :class:`~services.sim.world.SimWorld`; this module only maps
requests to it, its :class:`~services.sim.world.SimError` to clean error replies, and
publishes an :class:`~schemas.events.OutcomeRecorded` for every executed trajectory.
"""
from __future__ import annotations

import logging
import threading
from contextlib import contextmanager

from schemas.events import OutcomeRecorded
from schemas.sim import (
    EXECUTE_KEY,
    OBSERVE_KEY,
    RESET_KEY,
    ExecuteReply,
    ExecuteRequest,
    ObserveReply,
    ObserveRequest,
    ResetReply,
    ResetRequest,
)
from services.sim.scene import is_scene_name
from services.sim.world import SimError, SimWorld
from steerposer.bus import Bus, ServiceError

log = logging.getLogger("steerposer.sim")

SERVICE = "sim"


class SimService:
    def __init__(self, bus: Bus, world: SimWorld):
        self.bus = bus
        self.world = world
        # One PyBullet world, three queryables with their own worker threads.
        self._lock = threading.Lock()

    def register(self) -> None:
        self.bus.serve(RESET_KEY, ResetRequest, self.reset)
        self.bus.serve(OBSERVE_KEY, ObserveRequest, self.observe)
        self.bus.serve(EXECUTE_KEY, ExecuteRequest, self.execute)

    def reset(self, request: ResetRequest) -> ResetReply:
        if request.scene is not None and not is_scene_name(request.scene):
            # A path would let any bus client make the service read its files.
            raise ServiceError("invalid_scene", f"over the bus a scene is a name, not a path "
                               f"({request.scene!r}); put scene files in "
                               f"{self.world.settings.common.data_dir / 'scenes'}/")
        with self._lock, _as_service_errors():
            return self.world.reset(request.seed, request.scene, request.episode_id)

    def observe(self, request: ObserveRequest) -> ObserveReply:
        with self._lock, _as_service_errors():
            return self.world.observe(request.names, max_points=request.max_points,
                                      include_occupancy=request.include_occupancy,
                                      episode_id=request.episode_id)

    def execute(self, request: ExecuteRequest) -> ExecuteReply:
        with self._lock, _as_service_errors():
            reply = self.world.execute(request.waypoints, episode_id=request.episode_id)
        event = OutcomeRecorded(
            source=SERVICE, episode_id=request.episode_id, user_id=request.user_id,
            completed=reply.completed, grasped_object=reply.grasped_object,
            lifted=reply.lifted, reason=reply.reason, failure=reply.failure,
            sim_seconds=reply.sim_seconds)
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
