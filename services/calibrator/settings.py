"""Settings of the calibrator (env prefix ``STEERPOSER_CALIBRATOR_``)."""
from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.calibrator.reference import REFERENCES_DIR


class CalibratorSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STEERPOSER_CALIBRATOR_", extra="ignore")

    #: eps of the paper's normalised score (p - n) / (|p| + |n| + eps).
    eps: float = Field(default=1e-6, gt=0)
    #: A concept is relevant to a user when the liked and disliked interactions'
    #: projections differ by at least this (the mean over the layers of each layer's Cohen's
    #: d). Below it, alpha is 0 and the concept is marked
    #: irrelevant.
    min_separation: float = Field(default=0.3, ge=0)
    #: Fewer liked or disliked ratings than this: not enough to say, alpha 0.
    min_each: int = Field(default=2, ge=1)
    #: Layers to average over; empty: the vector's steering layers (what llm_steer adds
    #: the vector at), so the learned alpha is for the layers it is used at.
    layers: str = ""
    #: Backlog projections (imports) are asked from llm_steer in batches of this many
    #: interactions, every concept in one pass. Small enough that a live rating queued
    #: behind a batch still steers within a second or two (docs/benchmarks.md, "import").
    project_batch: int = Field(default=16, ge=1, le=4096)
    #: The backlog waits while an episode runs (TaskRequested seen, EpisodeClosed not
    #: yet), for at most this long per episode (a planner that died closes nothing).
    episode_pause_seconds: float = Field(default=300.0, ge=0)
    #: Alphas that backlog batches changed are published at most this often (each is a
    #: pass over the user's ratings); a live rating publishes at once.
    publish_interval: float = Field(default=2.0, ge=0)
    #: How long to wait for llm_steer on start before computing with what the log has.
    llm_wait_seconds: float = Field(default=120.0, ge=0)
    #: A live rating of an episode the calibrator has not seen yet waits this long for
    #: the episode's events before it is rejected (live deliveries are not in log order).
    episode_wait_seconds: float = Field(default=10.0, ge=0)
    #: After llm_steer failed to answer, wait this long before asking it again (ratings
    #: meanwhile are stored and counted once it answers).
    llm_retry_seconds: float = Field(default=5.0, gt=0)

    #: How long to wait on start for the planner (decision curves of rated episodes).
    planner_wait_seconds: float = Field(default=30.0, ge=0)
    #: Ask for a closed episode's decision curve right away, before anyone rates it, so
    #: a rating steers the next ask within a second or two.
    eager_curves: bool = True
    #: At most this many closed episodes wait for such a curve, the newest kept: a fleet
    #: that is never idle would grow the list without end. An older episode's curve is
    #: still computed when it is rated.
    eager_curves_max: int = Field(default=1000, ge=1)

    #: Where the concepts' reference scales are (``<concept>.reference.json``); empty:
    #: the checkout's datasets/concepts (services/calibrator/reference.py).
    references_dir: str = ""

    def references_path(self) -> Path:
        return Path(self.references_dir) if self.references_dir.strip() else REFERENCES_DIR

    def explicit_layers(self) -> list[int] | None:
        if not self.layers.strip():
            return None
        out: list[int] = []
        for part in self.layers.split(","):
            if "-" in part:
                a, b = part.split("-")
                out.extend(range(int(a), int(b) + 1))
            elif part.strip():
                out.append(int(part))
        return out
