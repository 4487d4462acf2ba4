"""Typed events: the contracts between SteerPoser's services.

Every event is a pydantic model in one discriminated union on ``type``. The wire
format is JSON (``event.model_dump_json()``); :func:`parse_event` turns bytes back
into the right model or raises :class:`EventError` saying exactly what is wrong.

``event_id`` is the idempotency key: the event log stores an id once, however often
a producer retries. Unknown fields are rejected (``extra="forbid"``) so a typo in a
producer fails loudly instead of silently dropping data.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)

SCHEMA_VERSION = 1

# Names are what a user types: letters, digits, '_', '-', '.', at most 64 chars.
# They also appear in Zenoh key expressions and file names, so no '/', '*', '$', '?', '#'.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
UserId = Annotated[str, Field(pattern=NAME_PATTERN)]
ConceptName = Annotated[str, Field(pattern=NAME_PATTERN)]
EpisodeId = Annotated[str, Field(pattern=NAME_PATTERN)]
#: A robot's id (``STEERPOSER_ROBOT_ID``): it is a segment of the robot's key expressions
#: (``steerposer/robots/<robot>/...``), so lowercase letters, digits and '-' only.
ROBOT_ID_PATTERN = r"^[a-z0-9-]{1,32}$"
RobotId = Annotated[str, Field(pattern=ROBOT_ID_PATTERN)]
#: The robot of a stack with one robot, and of events logged before robots had ids.
DEFAULT_ROBOT = "r1"

#: The range alpha is meaningful in (paper III.D); services may configure narrower.
ALPHA_LIMIT = 2.0
Alpha = Annotated[float, Field(ge=-ALPHA_LIMIT, le=ALPHA_LIMIT, allow_inf_nan=False)]


def new_id() -> str:
    return uuid.uuid4().hex


def derived_id(*parts: str) -> str:
    """An event id that is a function of ``parts``: an event a service derives again from
    the same input (a replay, a restart) is then stored once, as ids are the log's
    idempotency key."""
    return uuid.uuid5(uuid.NAMESPACE_URL, "steerposer:" + "\x1f".join(parts)).hex


def new_episode_id() -> str:
    return "ep-" + uuid.uuid4().hex[:12]


def utc_now() -> datetime:
    return datetime.now(UTC)


class EventError(ValueError):
    """A payload that is not a valid event. ``str()`` is a precise, one-line reason."""


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False, str_max_length=200_000)


class EventBase(StrictModel):
    event_id: str = Field(default_factory=new_id, min_length=8, max_length=64,
                          pattern=r"^[A-Za-z0-9_\-]+$")
    schema_version: int = Field(default=SCHEMA_VERSION, ge=1, le=SCHEMA_VERSION)
    ts: datetime = Field(default_factory=utc_now)
    source: str = Field(min_length=1, max_length=64, pattern=NAME_PATTERN)
    if TYPE_CHECKING:
        # every event has one (a Literal discriminator); declared for the type checker
        # only, so the fields' order on the wire stays each event's own
        type: str

    @field_validator("ts")
    @classmethod
    def _ts_is_utc(cls, value: datetime) -> datetime:
        if value.tzinfo is None:
            raise ValueError("ts must carry a timezone (UTC)")
        return value.astimezone(UTC)

    # --- what the log and the bus need to know about any event -----------------
    @property
    def routing_key(self) -> str:
        """The last segment of ``steerposer/events/<type>/<key>``: episode, else user."""
        return (getattr(self, "episode_id", None) or getattr(self, "user_id", None)
                or getattr(self, "concept", None) or "_")

    def user(self) -> str | None:
        return getattr(self, "user_id", None)

    def episode(self) -> str | None:
        return getattr(self, "episode_id", None)


# --------------------------------------------------------------------------------
# Episodes: ask -> plan -> act -> outcome
# --------------------------------------------------------------------------------
class TaskRequested(EventBase):
    """A user asked the robot something (``steerposer ask``)."""

    type: Literal["task_requested"] = "task_requested"
    episode_id: EpisodeId = Field(default_factory=new_episode_id)
    user_id: UserId
    #: The robot that serves it (``steerposer ask --robot``); events logged before
    #: robots had ids parse as the default robot.
    robot_id: RobotId = DEFAULT_ROBOT
    instruction: str = Field(min_length=1, max_length=2000)
    alpha_override: dict[ConceptName, Alpha] | None = None
    scene_seed: int | None = Field(default=None, ge=0, le=2**31 - 1)
    scene: str | None = Field(default=None, max_length=128)


class LmpCodeGenerated(EventBase):
    """One LMP call of the planner: what was asked, what came back, whether it ran."""

    type: Literal["lmp_code_generated"] = "lmp_code_generated"
    episode_id: EpisodeId
    user_id: UserId | None = None
    robot_id: RobotId = DEFAULT_ROBOT
    lmp: str = Field(max_length=64)
    prompt_id: str = Field(max_length=128)
    query: str = Field(max_length=8000)
    code: str = Field(max_length=50_000)
    steering: dict[ConceptName, float] = Field(default_factory=dict)
    layers: list[int] = Field(default_factory=list)
    prompt_tokens: int = Field(default=0, ge=0)
    new_tokens: int = Field(default=0, ge=0)
    seconds: float = Field(default=0.0, ge=0)
    ran: bool = False
    error: str | None = Field(default=None, max_length=4000)
    #: What constrained decoding changed in the model's output (cut 'or', replaced a
    #: hallucinated object, dropped a repeated or disallowed line, ...): the raw model's
    #: failures that never reached the sandbox. None: the producer does not record them.
    repairs: list[str] | None = Field(default=None, max_length=64)


class Waypoint(StrictModel):
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # xyzw
    gripper_open: bool = True
    speed: float | None = Field(default=None, gt=0, le=10)


class TrajectoryPlanned(EventBase):
    type: Literal["trajectory_planned"] = "trajectory_planned"
    episode_id: EpisodeId
    user_id: UserId | None = None
    robot_id: RobotId = DEFAULT_ROBOT
    target_object: str | None = Field(default=None, max_length=128)
    waypoints: list[Waypoint] = Field(max_length=10_000)
    planning_seconds: float = Field(default=0.0, ge=0)


class OutcomeRecorded(EventBase):
    """What the simulated robot did with a trajectory (published by sim)."""

    type: Literal["outcome_recorded"] = "outcome_recorded"
    episode_id: EpisodeId
    user_id: UserId | None = None
    robot_id: RobotId = DEFAULT_ROBOT
    completed: bool
    grasped_object: str | None = Field(default=None, max_length=128)
    lifted: bool = False
    reason: str | None = Field(default=None, max_length=2000)
    sim_seconds: float = Field(default=0.0, ge=0)
    #: Why the trajectory was not completed: "unreachable", "collision" or "timeout".
    failure: str | None = Field(default=None, max_length=64)
    #: The object the gripper let go of during the trajectory, and the receptacle it came
    #: to rest in (None: none, or nothing was let go). Events before put-into tasks: None.
    released_object: str | None = Field(default=None, max_length=128)
    placed_in: str | None = Field(default=None, max_length=128)


class EpisodeClosed(EventBase):
    """The planner's summary of an episode; the row users rate and query."""

    type: Literal["episode_closed"] = "episode_closed"
    episode_id: EpisodeId
    user_id: UserId
    #: The robot that ran it (old events: the default robot).
    robot_id: RobotId = DEFAULT_ROBOT
    instruction: str = Field(max_length=2000)
    chosen_object: str | None = Field(default=None, max_length=128)
    grasped_object: str | None = Field(default=None, max_length=128)
    success: bool
    alpha: dict[ConceptName, float] = Field(default_factory=dict)
    failure_mode: str | None = Field(default=None, max_length=64)
    reason: str | None = Field(default=None, max_length=4000)
    seconds: float = Field(default=0.0, ge=0)
    #: The planner's Rerun file (``<episode>.planner.rrd``), as before ``recordings``.
    recording: str | None = Field(default=None, max_length=1024)
    #: Every Rerun file of the episode, complete when this event is published: the
    #: planner's and the sim's (``rerun <files>`` shows them as one recording). Events
    #: logged before it existed parse with [].
    recordings: list[Annotated[str, Field(max_length=1024)]] = Field(default_factory=list,
                                                                     max_length=8)
    #: The scene as the decision saw it: its name, its objects in the order they were
    #: listed, and the numeric attributes they carry (healthiness, eco, ...). A rating of
    #: this episode is evidence about exactly those concepts (the calibrator's search).
    scene: str | None = Field(default=None, max_length=128)
    objects: list[str] = Field(default_factory=list, max_length=64)
    attributes: list[str] = Field(default_factory=list, max_length=64)
    #: The decision's probability per object, as it was steered.
    decision: dict[str, float] = Field(default_factory=dict)
    #: What the request asked: "grasp" (bring an object; ``chosen_object`` is it) or
    #: "put_into" (put ``grasped_object`` into a receptacle; ``chosen_object`` is the
    #: receptacle the decision chose, ``objects`` the receptacles). None in older events.
    task_kind: Literal["grasp", "put_into"] | None = None
    #: The receptacle the object came to rest in at the end (put_into), or None.
    placed_in: str | None = Field(default=None, max_length=128)


# --------------------------------------------------------------------------------
# Preferences: ratings -> projections -> alpha
# --------------------------------------------------------------------------------
class RatingSubmitted(EventBase):
    """A user's judgement of one interaction.

    ``score`` is on ``scale``: binary is -1 (disliked) or +1 (liked); stars are 1..5
    (3 is neutral). ``query``/``continuation`` hold the interaction's text (for an
    episode, the request and what the robot did; for an import, the dataset pair).
    """

    type: Literal["rating_submitted"] = "rating_submitted"
    user_id: UserId
    episode_id: EpisodeId | None = None
    scale: Literal["binary", "stars"] = "binary"
    score: float = Field(allow_inf_nan=False)
    query: str = Field(default="", max_length=8000)
    continuation: str = Field(default="", max_length=8000)
    origin: Literal["episode", "import"] = "episode"
    #: The one concept this rating is about (an imported pair's ``concept``): it teaches
    #: that concept's alpha only. None: it may be about any concept (the relevance test
    #: decides; an episode is about the concepts its scene's objects carry).
    concept: ConceptName | None = None

    @field_validator("score")
    @classmethod
    def _score_in_range(cls, value: float, info) -> float:
        scale = info.data.get("scale", "binary")
        if scale == "binary" and value not in (-1.0, 1.0):
            raise ValueError("a binary score is -1 (dislike) or +1 (like)")
        if scale == "stars" and not (1.0 <= value <= 5.0):
            raise ValueError("a star score is between 1 and 5")
        return value

    @property
    def weight(self) -> float:
        """Signed weight in [-1, 1]: >0 liked, <0 disliked, 0 neutral."""
        if self.scale == "binary":
            return self.score
        return (self.score - 3.0) / 2.0


class LayerProjection(StrictModel):
    layer: int = Field(ge=0)
    first: float
    second: float | None = None


class ProjectionsComputed(EventBase):
    """Hidden-state projections of one rated interaction onto a concept vector.

    Recorded so a replay of the log rebuilds the calibrator without the model,
    as long as the vector (``vector_id``) is unchanged.
    """

    type: Literal["projections_computed"] = "projections_computed"
    user_id: UserId
    rating_event_id: str = Field(max_length=64)
    concept: ConceptName
    vector_id: str = Field(max_length=128)
    #: layer ids, and the projections on the first and second component at each.
    #: Flat lists, not a list of objects: a replay parses 100,000s of these.
    layer_ids: list[int] = Field(max_length=1024)
    first: list[float] = Field(max_length=1024)
    second: list[float | None] = Field(default_factory=list, max_length=1024)

    @model_validator(mode="after")
    def _aligned(self) -> ProjectionsComputed:
        if len(self.first) != len(self.layer_ids) or (
                self.second and len(self.second) != len(self.layer_ids)):
            raise ValueError("layer_ids, first and second must have the same length")
        return self

    @classmethod
    def from_layers(cls, layers: list[LayerProjection], **kw) -> ProjectionsComputed:
        layers = sorted(layers, key=lambda p: p.layer)
        return cls(layer_ids=[p.layer for p in layers], first=[p.first for p in layers],
                   second=[p.second for p in layers], **kw)


class DecisionCurveComputed(EventBase):
    """What the decision gives one rated episode's request and scene at each candidate
    alpha of one concept (the planner's ``decision_curve``).

    Recorded so a replay rebuilds the calibrator's episode search without the model, as
    long as the vector (``vector_id``) and the decision prompt (``prompt_id``) are
    unchanged.
    """

    type: Literal["decision_curve_computed"] = "decision_curve_computed"
    episode_id: EpisodeId
    user_id: UserId
    concept: ConceptName
    vector_id: str = Field(max_length=128)
    prompt_id: str = Field(max_length=128)
    alphas: list[float] = Field(min_length=1, max_length=64)
    #: per alpha, the probability of each of ``objects``
    objects: list[str] = Field(min_length=1, max_length=64)
    probabilities: list[list[float]] = Field(max_length=64)

    @model_validator(mode="after")
    def _aligned(self) -> DecisionCurveComputed:
        if len(self.probabilities) != len(self.alphas) or any(
                len(row) != len(self.objects) for row in self.probabilities):
            raise ValueError("probabilities must be [len(alphas)][len(objects)]")
        return self


class ReferenceCurveComputed(EventBase):
    """What the decision gives a concept's reference request and objects at each
    candidate alpha (datasets/concepts/<concept>.reference.json; the planner's
    ``decision_curve``). The calibrator turns a user's level on the concept, from their
    rated texts, into an alpha with it (services/calibrator/reference.py).

    Recorded so a replay rebuilds those alphas without the model while ``vector_id`` and
    ``reference_id`` are unchanged.
    """

    type: Literal["reference_curve_computed"] = "reference_curve_computed"
    concept: ConceptName
    vector_id: str = Field(max_length=128)
    prompt_id: str = Field(max_length=128)
    #: digest of the reference file the curve was computed for
    reference_id: str = Field(max_length=64)
    instruction: str = Field(min_length=1, max_length=2000)
    objects: list[str] = Field(min_length=2, max_length=64)
    #: each object's level on the concept, 0..1
    levels: list[float] = Field(min_length=2, max_length=64)
    alphas: list[float] = Field(min_length=1, max_length=64)
    #: per alpha, the probability of each of ``objects``
    probabilities: list[list[float]] = Field(max_length=64)

    @model_validator(mode="after")
    def _aligned(self) -> ReferenceCurveComputed:
        if len(self.levels) != len(self.objects) or any(not 0 <= v <= 1 for v in self.levels):
            raise ValueError("levels must be one per object, each in [0, 1]")
        if len(self.probabilities) != len(self.alphas) or any(
                len(row) != len(self.objects) for row in self.probabilities):
            raise ValueError("probabilities must be [len(alphas)][len(objects)]")
        return self


class LayerAlpha(StrictModel):
    layer: int
    pos: float
    neg: float
    score: float
    strength: float


class AlphaUpdated(EventBase):
    type: Literal["alpha_updated"] = "alpha_updated"
    user_id: UserId
    concept: ConceptName
    alpha: float = Field(ge=-ALPHA_LIMIT, le=ALPHA_LIMIT)
    layers: list[LayerAlpha] = Field(default_factory=list, max_length=1024)
    n_ratings: int = Field(ge=0)
    relevant: bool = True
    vector_id: str | None = Field(default=None, max_length=128)
    #: Where ``alpha`` comes from: "texts" (the paper's projection formula over rated
    #: texts), "text_level" (the user's level on the concept from their rated texts, put
    #: on the concept's reference scale: the alpha at which the decision picks the
    #: reference object of that level) or "episodes" (the alpha whose decisions best
    #: explain the user's rated episodes). ``text_alpha`` is the paper's value, kept
    #: beside it either way.
    method: Literal["texts", "text_level", "episodes"] = "texts"
    text_alpha: float | None = Field(default=None, ge=-ALPHA_LIMIT, le=ALPHA_LIMIT)
    #: The user's level on the concept from their rated texts (0..1: how often a liked
    #: interaction lies further along the concept than a disliked one), and the reference
    #: object nearest it, when the texts are relevant and the reference curve is known.
    text_level: float | None = Field(default=None, ge=0, le=1)
    reference_object: str | None = Field(default=None, max_length=200)
    #: Why the concept does not steer, when it doesn't ("too few ratings: ...").
    reason: str | None = Field(default=None, max_length=500)
    #: The episode search: rated episodes the chosen alpha explains, out of how many.
    episodes_explained: int | None = Field(default=None, ge=0)
    episodes_rated: int | None = Field(default=None, ge=0)
    #: Objects the user liked that the decision picks at no alpha of this concept for the
    #: requests they were liked on: this concept's steering cannot bring them.
    out_of_reach: list[str] = Field(default_factory=list, max_length=64)
    #: The user liked no rated episode, and disliked every object the decision picks at
    #: some alpha for those requests: what they want is on no alpha of this concept.
    all_disliked: list[str] = Field(default_factory=list, max_length=64)


class SteeringVectorTrained(EventBase):
    type: Literal["steering_vector_trained"] = "steering_vector_trained"
    concept: ConceptName
    vector_id: str = Field(max_length=128)
    path: str = Field(max_length=1024)
    method: Literal["pca", "mean_diff"]
    model_id: str = Field(max_length=512)
    num_layers: int = Field(ge=1)
    hidden_size: int = Field(ge=1)
    token_position: str = Field(max_length=32)
    dataset_hash: str = Field(max_length=128)
    n_pairs: int = Field(ge=1)
    explained_variance: list[float] = Field(default_factory=list, max_length=1024)


# --------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------
class ErrorRaised(EventBase):
    """Input that a service rejected. Nothing is dropped silently: this is the trace."""

    type: Literal["error_raised"] = "error_raised"
    code: str = Field(max_length=64)          # e.g. "malformed_event", "unknown_user"
    message: str = Field(max_length=4000)
    key_expr: str | None = Field(default=None, max_length=1024)
    episode_id: EpisodeId | None = None
    user_id: UserId | None = None
    robot_id: RobotId | None = None
    offending_event_id: str | None = Field(default=None, max_length=64)
    payload_excerpt: str | None = Field(default=None, max_length=1000)


Event = Annotated[
    (
        TaskRequested
        | LmpCodeGenerated
        | TrajectoryPlanned
        | OutcomeRecorded
        | EpisodeClosed
        | RatingSubmitted
        | ProjectionsComputed
        | DecisionCurveComputed
        | ReferenceCurveComputed
        | AlphaUpdated
        | SteeringVectorTrained
        | ErrorRaised
    ),
    Field(discriminator="type"),
]

EVENT_ADAPTER: TypeAdapter[Event] = TypeAdapter(Event)
EVENT_TYPES: dict[str, type[EventBase]] = {
    m.model_fields["type"].default: m
    for m in (TaskRequested, LmpCodeGenerated, TrajectoryPlanned, OutcomeRecorded,
              EpisodeClosed, RatingSubmitted, ProjectionsComputed, DecisionCurveComputed,
              ReferenceCurveComputed, AlphaUpdated, SteeringVectorTrained, ErrorRaised)
}

MAX_EVENT_BYTES = 1_000_000
#: What an event parsed from the wire must carry itself. A default made up while parsing
#: would give each re-send of the same payload a new id (stored once per retry) and time.
WIRE_REQUIRED = frozenset({"event_id", "ts"})


def _named(event: EventBase) -> EventBase:
    if not event.model_fields_set >= WIRE_REQUIRED:
        missing = " and ".join(sorted(WIRE_REQUIRED - event.model_fields_set))
        raise EventError(f"invalid {event.type}: an event on the wire must carry {missing}")
    return event


def describe_validation_error(err: ValidationError,
                              name: Callable[[tuple], str] | None = None) -> str:
    """The first five errors as ``field: message``; ``name`` turns an error's location
    into what the reader knows it by (default: the dotted path)."""
    parts = []
    for e in err.errors()[:5]:
        loc = tuple(e.get("loc", ()))
        where = name(loc) if name else ".".join(str(x) for x in loc) or "<root>"
        parts.append(f"{where}: {e.get('msg')}")
    more = "" if err.error_count() <= 5 else f" (+{err.error_count() - 5} more)"
    return "; ".join(parts) + more


def parse_event(data: bytes | str | dict[str, Any]) -> EventBase:
    """Parse JSON bytes/str (or an already decoded dict) into its event model."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        if len(data) > MAX_EVENT_BYTES:
            raise EventError(f"event is {len(data)} bytes, over the {MAX_EVENT_BYTES} limit")
        try:  # fast path: pydantic-core parses and validates in one go
            return _named(EVENT_ADAPTER.validate_json(data))
        except (ValidationError, ValueError, RecursionError):
            pass  # fall through for a precise message
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError as e:
            raise EventError(f"event is not UTF-8: {e}") from None
    if isinstance(data, str):
        if len(data) > MAX_EVENT_BYTES:
            raise EventError(f"event is {len(data)} chars, over the {MAX_EVENT_BYTES} limit")
        try:
            data = json.loads(data)
        except (json.JSONDecodeError, RecursionError) as e:
            raise EventError(f"event is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise EventError(f"event must be a JSON object, got {type(data).__name__}")
    kind = data.get("type")
    # (a dict or list here is unhashable: `in` would raise TypeError, which nobody
    # catches; it killed the event log's batch and a subscriber's worker thread)
    if not isinstance(kind, str) or kind not in EVENT_TYPES:
        raise EventError(f"unknown event type {kind!r}; expected one of {sorted(EVENT_TYPES)}")
    try:
        return _named(EVENT_ADAPTER.validate_python(data))
    except ValidationError as e:
        raise EventError(f"invalid {kind}: {describe_validation_error(e)}") from None
    except RecursionError:
        raise EventError("event is nested too deeply") from None
