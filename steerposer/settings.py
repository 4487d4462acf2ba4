"""Settings every process shares. Each service adds its own settings class.

All settings come from environment variables with defaults (pydantic-settings), so
``docker compose``, ``steerposer up`` and tests configure processes the same way.
"""
from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class CommonSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STEERPOSER_", extra="ignore")

    #: Event log, vectors, model cache, recordings. Everything a run writes.
    data_dir: Path = Path("./data")
    #: The Zenoh endpoint every process connects to (a router; `steerposer up` starts
    #: one here when none answers, as the eclipse/zenoh container does in compose).
    zenoh_router: str = "tcp/127.0.0.1:7447"
    #: Endpoints this process listens on. Loopback only by default: a peer with no
    #: listen setting would listen on every interface.
    zenoh_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:0"])
    #: "client" (default) or "peer". Client of the router by default: on zenoh 1.10.2,
    #: peers connected only through a router (gossip and multicast off) never saw each
    #: other's queryables or subscribers here, while clients route through it at ~0.3 ms.
    #: "peer" is for a router-less mesh with explicit `zenoh_listen`/`zenoh_router` lists.
    zenoh_mode: str = "client"
    #: Optional Zenoh user/password authentication (see docs/security.md).
    zenoh_user: str | None = None
    zenoh_password: str | None = None
    #: Default timeout of a request/reply over the bus, seconds.
    request_timeout: float = 30.0

    def path(self, *parts: str) -> Path:
        p = self.data_dir.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p
