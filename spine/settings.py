"""Settings every process shares. Each service adds its own settings class.

All settings come from environment variables with defaults (pydantic-settings), so
``docker compose``, ``steerposer up`` and tests configure processes the same way.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from schemas.events import DEFAULT_ROBOT, ROBOT_ID_PATTERN, describe_validation_error


class CommonSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STEERPOSER_", extra="ignore")

    #: Event log, vectors, model cache, recordings. Everything a run writes.
    data_dir: Path = Path("./data")
    #: The Zenoh endpoint every process connects to (a router; `steerposer up` starts
    #: one here when none answers, as the eclipse/zenoh container does in compose).
    zenoh_router: str = "tcp/127.0.0.1:7447"
    #: The router only (`python -m spine.router`, the router `steerposer up` starts):
    #: other routers to connect to, forming a mesh (JSON list or comma-separated
    #: endpoints, e.g. ``tcp/10.0.0.2:7447``). Each process stays a client of its nearest
    #: router; the routers forward between their clients, and a router re-connects by
    #: itself when the link between them comes back (docs/architecture.md, "Zenoh").
    zenoh_router_peers: Annotated[list[str], NoDecode] = Field(default_factory=list)
    #: Endpoints this process listens on (JSON list or comma-separated, as above).
    #: Loopback only by default: a peer with no listen setting would listen on every
    #: interface.
    zenoh_listen: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:0"])
    #: "client" (default) or "peer". Client of the router by default: on zenoh 1.10.2,
    #: peers connected only through a router (gossip and multicast off) never saw each
    #: other's queryables or subscribers here, while clients route through it at ~0.3 ms.
    #: "peer" is for a router-less mesh with explicit `zenoh_listen`/`zenoh_router` lists.
    zenoh_mode: str = "client"
    #: Optional Zenoh user/password authentication (see docs/security.md, "Bus access").
    zenoh_user: str | None = None
    zenoh_password: str | None = None
    #: The password read from a file instead (compose mounts generated secrets; a
    #: password in an environment variable shows in `docker inspect`).
    zenoh_password_file: Path | None = None
    #: The router only (`python -m spine.router`, `steerposer up`): a Zenoh JSON5
    #: config file loaded first, for authentication and access control
    #: (`zenoh/router.json5`). Empty: no authentication (the loopback default).
    zenoh_router_config: Path | None = None
    #: The router only: the user/password dictionary (`user:password` lines), replacing
    #: `transport/auth/usrpwd/dictionary_file` of `zenoh_router_config`.
    zenoh_credentials_file: Path | None = None
    #: The robot this process belongs to (its sim and planner): a segment of the robot's
    #: key expressions (``steerposer/robots/<robot>/...``) and the ``robot_id`` of its
    #: events. ``steerposer up --robots N`` gives r1..rN; two robots may not share one.
    robot_id: str = Field(default=DEFAULT_ROBOT, pattern=ROBOT_ID_PATTERN)
    #: Default timeout of a request/reply over the bus, seconds.
    request_timeout: float = 30.0
    #: How long a CLI call tries to reach the router before it says it can't (services
    #: keep trying for ever, so they can start in any order).
    cli_connect_timeout: float = 5.0
    #: `steerposer ratings import` limits: file size, rated pairs per import, characters
    #: per text. 10,000 pairs take the calibrator minutes (docs/benchmarks.md, "import").
    import_max_bytes: int = Field(default=20_000_000, ge=1)
    import_max_pairs: int = Field(default=10_000, ge=1)
    import_max_text_chars: int = Field(default=4_000, ge=1, le=8_000)

    @field_validator("zenoh_router_peers", "zenoh_listen", mode="before")
    @classmethod
    def _endpoint_list(cls, v: object) -> object:
        # An environment variable: a JSON list, or endpoints separated by commas.
        if isinstance(v, str):
            v = v.strip()
            if v.startswith("["):
                return json.loads(v)
            return [e.strip() for e in v.split(",") if e.strip()]
        return v

    def zenoh_secret(self) -> str | None:
        """The bus password: ``zenoh_password``, else the first line of the password file."""
        if self.zenoh_password:
            return self.zenoh_password
        if self.zenoh_password_file is None:
            return None
        try:
            return self.zenoh_password_file.read_text().strip() or None
        except OSError as e:
            raise ValueError(f"cannot read STEERPOSER_ZENOH_PASSWORD_FILE "
                             f"{self.zenoh_password_file}: {e.strerror}") from None

    def path(self, *parts: str) -> Path:
        p = self.data_dir.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p


SettingsT = TypeVar("SettingsT", bound=BaseSettings)
#: The exit code of a process that refused its settings or arguments (argparse uses it
#: too): `steerposer up` does not restart such a process, since it would refuse again.
CONFIG_EXIT = 2


def describe_settings_error(cls: type[BaseSettings], err: ValidationError) -> str:
    """``bad settings: STEERPOSER_LOG_COMPACT_INTERVAL: Input should be greater than 0``:
    each failing field by the environment variable that sets it."""
    prefix = str(cls.model_config.get("env_prefix", ""))
    return "bad settings: " + describe_validation_error(
        err, lambda loc: f"{prefix}{str(loc[0]).upper()}" if loc else f"{prefix}*")


def settings_or_exit(process: str, cls: type[SettingsT], **overrides: Any) -> SettingsT:
    """``cls(**overrides)`` for a process's ``__main__``, or one line on stderr naming the
    setting that does not parse and exit 2: a bad environment variable is the user's
    mistake to mend, not a traceback."""
    try:
        return cls(**overrides)
    except ValidationError as e:
        print(f"{process}: {describe_settings_error(cls, e)}", file=sys.stderr, flush=True)
        raise SystemExit(CONFIG_EXIT) from None
