"""The sim over the bus, with the same methods as services.sim.world.SimWorld."""
from __future__ import annotations

from schemas.events import Waypoint
from schemas.sim import (
    CLOSE_EPISODE_KEY,
    EXECUTE_KEY,
    OBSERVE_KEY,
    RESET_KEY,
    CloseEpisodeReply,
    CloseEpisodeRequest,
    ExecuteReply,
    ExecuteRequest,
    ObserveReply,
    ObserveRequest,
    ResetReply,
    ResetRequest,
)


class BusWorld:
    def __init__(self, bus, timeout: float = 120.0, user_id: str | None = None):
        self.bus = bus
        self.timeout = timeout
        self.user_id = user_id

    def reset(self, seed: int = 0, scene: str | None = None,
              episode_id: str | None = None) -> ResetReply:
        return self.bus.request(RESET_KEY, ResetRequest(seed=seed, scene=scene, episode_id=episode_id),
                                ResetReply, timeout=self.timeout)

    def observe(self, names: list[str], max_points: int = 256, include_occupancy: bool = True,
                episode_id: str | None = None) -> ObserveReply:
        request = ObserveRequest(names=names, max_points=max_points,
                                 include_occupancy=include_occupancy, episode_id=episode_id)
        return self.bus.request(OBSERVE_KEY, request, ObserveReply, timeout=self.timeout)

    def execute(self, waypoints: list[Waypoint], episode_id: str | None = None) -> ExecuteReply:
        request = ExecuteRequest(episode_id=episode_id, user_id=self.user_id, waypoints=waypoints)
        return self.bus.request(EXECUTE_KEY, request, ExecuteReply, timeout=self.timeout)

    def close_episode(self, episode_id: str) -> str | None:
        """Have the sim finish the episode's recording; its path. Bounded (10 s at most): a
        sim that is down (Unavailable at once) or hung must not hold up the episode."""
        reply = self.bus.request(CLOSE_EPISODE_KEY, CloseEpisodeRequest(episode_id=episode_id),
                                 CloseEpisodeReply, timeout=min(self.timeout, 10.0), grace=0.5)
        return reply.recording
