"""One robot's sim over the bus, with the same methods as services.sim.world.SimWorld.

Keys: ``steerposer/robots/<robot>/sim/...``. A sim that stops answering (it died, or its
robot went away mid-episode) raises :class:`RobotLost`, and :meth:`BusWorld.take_lost`
tells the episode runner so, which closes the episode as ``robot_lost`` with the reason.
"""
from __future__ import annotations

from schemas.events import DEFAULT_ROBOT, Waypoint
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
from spine.errors import Cancelled, Unavailable


class RobotLost(Unavailable):
    """The robot's sim does not answer (down, or it died during the request)."""


class BusWorld:
    def __init__(self, bus, timeout: float = 120.0, user_id: str | None = None,
                 robot_id: str = DEFAULT_ROBOT):
        self.bus = bus
        self.timeout = timeout
        self.user_id = user_id
        self.robot_id = robot_id
        self.keys = sim_keys(robot_id)
        self._lost: str | None = None

    def _request(self, key: str, request, reply_model, timeout: float, grace: float = 1.0):
        try:
            return self.bus.request(key, request, reply_model, timeout=timeout, grace=grace)
        except Cancelled:
            raise  # this planner is stopping: not the robot's fault
        except (Unavailable, TimeoutError) as e:
            self._lost = (f"robot {self.robot_id}'s sim stopped answering "
                          f"({type(e).__name__}: {e})")
            raise RobotLost(self._lost) from None

    def take_lost(self) -> str | None:
        """Why the robot was lost since the last call (None: it was not); clears it."""
        lost, self._lost = self._lost, None
        return lost

    def reset(self, seed: int = 0, scene: str | None = None,
              episode_id: str | None = None) -> ResetReply:
        return self._request(self.keys.reset,
                             ResetRequest(seed=seed, scene=scene, episode_id=episode_id),
                             ResetReply, self.timeout)

    def observe(self, names: list[str], max_points: int = 256, include_occupancy: bool = True,
                episode_id: str | None = None) -> ObserveReply:
        request = ObserveRequest(names=names, max_points=max_points,
                                 include_occupancy=include_occupancy, episode_id=episode_id)
        return self._request(self.keys.observe, request, ObserveReply, self.timeout)

    def execute(self, waypoints: list[Waypoint], episode_id: str | None = None) -> ExecuteReply:
        request = ExecuteRequest(episode_id=episode_id, user_id=self.user_id, waypoints=waypoints)
        return self._request(self.keys.execute, request, ExecuteReply, self.timeout)

    def close_episode(self, episode_id: str) -> str | None:
        """Have the sim finish the episode's recording; its path. Bounded (10 s at most): a
        sim that is down (Unavailable at once) or hung must not hold up the episode."""
        reply = self.bus.request(self.keys.close_episode,
                                 CloseEpisodeRequest(episode_id=episode_id),
                                 CloseEpisodeReply, timeout=min(self.timeout, 10.0), grace=0.5)
        return reply.recording
