"""Request/reply models of the planner's queryables.

- ``steerposer/planner/decision_curve``  DecisionCurveRequest -> DecisionCurveReply (any
  one planner answers: the curve does not depend on the robot)
- ``steerposer/robots/<robot>/planner/state``  PlannerStateRequest -> PlannerState (what
  the robot's planner is doing: ``steerposer status``, and ``ask`` picking a free robot)

The decision curve is what the planner's decision LMP would give one request in one
scene at each of several alphas of one concept: the calibrator uses it to find the alpha
that explains a user's rated episodes (docs/architecture.md, "Learning alpha").
"""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from schemas.events import ALPHA_LIMIT, ConceptName, EpisodeId, RobotId, StrictModel, UserId

KEY_DECISION_CURVE = "steerposer/planner/decision_curve"


def planner_state_key(robot_id: str) -> str:
    return f"steerposer/robots/{robot_id}/planner/state"


class PlannerStateRequest(StrictModel):
    pass


class PlannerState(StrictModel):
    """What one robot's planner is doing. A robot is *free* when no episode runs on it and
    none waits for it (``steerposer ask`` without ``--robot`` takes the first free one)."""

    robot_id: RobotId
    #: the episode running now, its user and request (None: idle)
    episode_id: EpisodeId | None = None
    user_id: UserId | None = None
    instruction: str | None = Field(default=None, max_length=2000)
    #: seconds the running episode has taken so far
    running_seconds: float | None = None
    #: tasks received and waiting behind it
    queued: int = Field(default=0, ge=0)
    episodes_closed: int = Field(default=0, ge=0)

    @property
    def free(self) -> bool:
        return self.episode_id is None and self.queued == 0


class DecisionCurveRequest(StrictModel):
    instruction: str = Field(min_length=1, max_length=2000)
    #: the scene's objects, in the order the episode listed them
    objects: list[str] = Field(min_length=2, max_length=64)
    concept: ConceptName
    alphas: list[float] = Field(min_length=1, max_length=64)
    #: other concepts' alphas, held fixed along the curve
    base_alpha: dict[ConceptName, float] = Field(default_factory=dict)
    #: the episode's task (EpisodeClosed.task_kind): "put_into" asks which receptacle
    #: ``movable`` goes into. None: the planner uses what it knows of the episode
    #: (it ran it), else "grasp".
    task_kind: Literal["grasp", "put_into"] | None = None
    movable: str | None = Field(default=None, max_length=128)

    @model_validator(mode="after")
    def _in_range(self) -> DecisionCurveRequest:
        bad = [a for a in list(self.alphas) + list(self.base_alpha.values())
               if not -ALPHA_LIMIT <= a <= ALPHA_LIMIT]
        if bad:
            raise ValueError(f"alphas must be in [-{ALPHA_LIMIT}, {ALPHA_LIMIT}]; got {bad}")
        if len(set(self.objects)) != len(self.objects):
            raise ValueError("objects must be distinct")
        return self


class DecisionCurveReply(StrictModel):
    alphas: list[float]
    #: per alpha: probability per object
    probabilities: list[dict[str, float]]
    prompt_id: str
    seconds: float
