"""Settings of the event log (env prefix STEERPOSER_LOG_)."""
from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from spine.settings import CommonSettings


class EventLogSettings(CommonSettings):
    model_config = SettingsConfigDict(env_prefix="STEERPOSER_LOG_", extra="ignore")

    #: Roll the WAL into Parquet after this many events in a segment...
    roll_events: int = 50_000
    #: ...or when the segment is this old (seconds), whichever comes first.
    roll_seconds: float = 5.0
    #: Merge a (day, type) partition's Parquet files into one once it holds this many
    #: (every roll adds a small file to each partition it touched); 0: never.
    compact_min_files: int = Field(default=32, ge=0)
    #: How often (s) the log looks for partitions to merge.
    compact_interval: float = Field(default=30.0, gt=0)
    #: Group commit: at most this many events per fsync.
    batch_max: int = 5000
    #: How long a batch waits for more events before its fsync (ms). Small: latency.
    batch_wait_ms: float = 1.0
    #: A query is interrupted after this many seconds.
    query_timeout: float = 30.0
    #: What one query may use: memory (MB, also the cap on spilling to disk) and threads.
    query_memory_mb: int = 1024
    query_threads: int = 2
    #: fsync the WAL. Off only for benchmarks that measure the cost of it.
    fsync: bool = True
    #: On SIGINT/SIGTERM the log keeps storing and acknowledging while other processes
    #: are stopping (their ``steerposer/stopping/*`` tokens), at most this long (s), so
    #: what they publish on the way out (an interrupted EpisodeClosed) is stored.
    stop_wait_seconds: float = 12.0
    #: ... after giving processes signalled with it this long to say they are stopping.
    stop_grace_seconds: float = 0.3

    @classmethod
    def load(cls) -> EventLogSettings:
        # Shared STEERPOSER_* settings (data dir, router) come from CommonSettings.
        common = CommonSettings()
        return cls(**{**common.model_dump(), **cls().model_dump(exclude_unset=True)})
