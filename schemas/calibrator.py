"""Request/reply models of the calibrator (``steerposer/calibrator/*``)."""
from __future__ import annotations

from pydantic import Field

from schemas.events import AlphaUpdated, ConceptName, StrictModel, UserId

KEY_ALPHA = "steerposer/calibrator/alpha"
KEY_VALIDATE = "steerposer/calibrator/validate"


class AlphaRequest(StrictModel):
    user_id: UserId
    concept: ConceptName | None = None
    #: a rating's event id: the reply says whether the calibrator has taken it in yet
    rating_event_id: str | None = Field(default=None, max_length=64)


class AlphaReply(StrictModel):
    user_id: UserId
    alphas: list[AlphaUpdated]
    #: with ``rating_event_id``: has that rating been applied (False: still queued)
    rating_applied: bool | None = None
    #: the user's ratings stored but not in their alpha yet (an import being absorbed)
    pending: int = Field(default=0, ge=0)


class ValidateRequest(StrictModel):
    user_id: UserId
    concept: ConceptName = "healthiness"
    train_fraction: float = Field(default=0.7, gt=0.0, lt=1.0)
    seed: int = Field(default=0, ge=0)


class HeldOutPair(StrictModel):
    query: str
    liked: str
    disliked: str
    margin_alpha: float      # loglik(liked) - loglik(disliked), steered at alpha
    margin_zero: float       # the same at alpha = 0


class ValidateReply(StrictModel):
    user_id: UserId
    concept: ConceptName
    n_train: int
    n_test: int
    alpha: float
    relevant: bool
    pairs: int
    prefer_liked_at_alpha: float   # share of held-out pairs where liked > disliked
    prefer_liked_at_zero: float
    mean_margin_alpha: float
    mean_margin_zero: float
    seed: int
    details: list[HeldOutPair] = Field(default_factory=list)
