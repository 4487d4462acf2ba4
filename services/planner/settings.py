"""Planner settings: environment variables STEERPOSER_PLANNER_* with defaults that work."""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from spine.settings import CommonSettings


class PlannerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STEERPOSER_PLANNER_", extra="ignore")

    #: "decision": a steered decision LMP (natural language, llm_steer's choose) picks the
    #: object and the code LMPs run unsteered; "planner": the planner LMP itself is
    #: steered and writes its own "# Decision:" line (the paper's setup).
    steering_mode: Literal["decision", "planner"] = "decision"
    #: Phrasing of the decision LMP: "narrative" (complete "...brought the user the")
    #: or "chat" (a system line, "Reply with the object name only"); docs/planner.md.
    decision_style: Literal["narrative", "chat"] = "narrative"
    #: The decision's scoring (services/planner/decision.py, DEFAULT_SCORING; measured in
    #: docs/steering.md, "One scoring for every scene"). It lists the objects in several
    #: cyclic orders and averages (order debiasing): ``decision_rotations`` evenly spaced
    #: ones (0: every rotation).
    decision_debias_order: bool = True
    decision_rotations: int = Field(default=0, ge=0, le=64)
    #: Weight of the content-free baseline subtracted from each object's decision score
    #: (contextual calibration; 0 turns it off). docs/steering.md, "The decision".
    decision_calibration: float = Field(default=0.0, ge=0.0, le=2.0)
    #: Weight of the request's own unsteered score subtracted from the steered one
    #: (contrastive scoring; with 0, no antisymmetric part and gain 1: no unsteered rows).
    decision_contrast: float = Field(default=0.9, ge=0.0, le=1.0)
    #: Weight of the part of the steering's change that flips sign with alpha (against
    #: the plain change; 0: plain only, and no mirrored rows).
    decision_antisymmetric: float = Field(default=0.9, ge=0.0, le=1.0)
    #: Weight of the steering's change against the unsteered prior.
    decision_gain: float = Field(default=10.0, gt=0.0, le=100.0)
    #: Further LMPs to steer in either mode, e.g. ["composer"].
    extra_steered: list[str] = Field(default_factory=list)
    #: Steering layers for every steered call; empty: llm_steer's configured layers.
    layers: list[int] = Field(default_factory=list)
    #: Answer a repeated LMP call (same prompt, objects and steering) from a cache, as
    #: VoxPoser does. Decoding is greedy, so the cached code is what the model would
    #: write again; off, every call goes to the model (the benchmark's cold numbers).
    lmp_cache: bool = True
    #: Keep those programs on disk too (the unsteered ones: in decision mode every code
    #: LMP), so a planner started again answers a repeated call at once. Keyed on
    #: llm_steer's model and decoder as well: another model never gets an old program.
    lmp_cache_persist: bool = True
    #: Their folder; None: <data_dir>/lmp_cache. Planners may share one.
    lmp_cache_dir: str | None = None
    #: Order few-shot examples so the one most like the query stands last.
    order_examples: bool = True
    #: Scene for tasks that name none (None: the sim's default).
    default_scene: str | None = None
    #: Sandbox limits per episode.
    sandbox_cpu_seconds: int = Field(default=20, ge=1, le=600)
    sandbox_memory_mb: int = Field(default=1536, ge=256, le=16384)
    sandbox_wall_seconds: float = Field(default=20.0, gt=0, le=600)
    #: Seconds to wait for one llm_steer / sim request.
    llm_timeout: float = Field(default=300.0, gt=0)
    #: A model call that reached llm_steer but got no reply because the route was lost (a
    #: cut link between routers, a restarted llm_steer) is sent again for up to this long
    #: (spine.bus ``retry_lost``); a model call may run twice with no harm. 0: fail at once.
    llm_retry_lost: float = Field(default=30.0, ge=0)
    sim_timeout: float = Field(default=120.0, gt=0)
    #: On SIGINT/SIGTERM, how long the episode in progress may take to end (its model
    #: calls are cancelled, so usually well under a second) before the planner closes it
    #: as interrupted itself; then the log must acknowledge within 10 s.
    stop_seconds: float = Field(default=5.0, gt=0, le=60)
    #: Write <data_dir>/recordings/<episode_id>.planner.rrd for every episode.
    record: bool = True
    #: On start, have llm_steer compute the few-shot prefixes a first episode needs
    #: (lmps.WARM_CALLS, ~5 s of the model), so the first ask is not the slow one.
    warm_up: bool = True
    #: Port of the Rerun web viewer that ``--serve`` starts on 127.0.0.1 (the sim's
    #: uses 9090).
    web_port: int = Field(default=9091, ge=1, le=65535)

    @property
    def common(self) -> CommonSettings:
        return CommonSettings()

    def program_store_dir(self) -> Path:
        return Path(self.lmp_cache_dir) if self.lmp_cache_dir else \
            self.common.data_dir / "lmp_cache"
