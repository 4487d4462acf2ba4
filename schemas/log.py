"""Request/reply messages of the event log (``steerposer/log/{query,replay,status}``)."""
from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from schemas.events import EVENT_TYPES, NAME_PATTERN, StrictModel

QUERY_KEY = "steerposer/log/query"
REPLAY_KEY = "steerposer/log/replay"
STATUS_KEY = "steerposer/log/status"


class QueryRequest(StrictModel):
    sql: str = Field(min_length=1, max_length=20_000)
    max_rows: int = Field(default=10_000, ge=1, le=1_000_000)


class QueryReply(StrictModel):
    columns: list[str]
    types: list[str]
    rows: list[list[Any]]
    truncated: bool = False
    seconds: float = 0.0


class ReplayRequest(StrictModel):
    """Events in log order, filtered. Every filter is optional."""

    types: list[str] | None = Field(default=None, max_length=len(EVENT_TYPES))
    user_id: str | None = Field(default=None, pattern=NAME_PATTERN)
    episode_id: str | None = Field(default=None, pattern=NAME_PATTERN)
    since: datetime | None = None
    until: datetime | None = None
    after_seq: int | None = Field(default=None, ge=0)
    limit: int | None = Field(default=None, ge=1, le=10_000_000)
    chunk: int = Field(default=2000, ge=1, le=50_000)


class ReplayChunk(StrictModel):
    """One reply of a replay: events as their JSON text, in log order."""

    events: list[str]
    first_seq: int | None = None
    last_seq: int | None = None
    done: bool = False


class StatusRequest(StrictModel):
    pass


class LogStatus(StrictModel):
    events: int
    wal_events: int
    parquet_files: int
    last_seq: int
    rejected: int
    duplicates: int = 0
    data_dir: str
    duckdb_file: str
