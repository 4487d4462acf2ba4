"""Request/reply models of the llm_steer service (key expressions ``steerposer/llm/*``).

Keys and what they take:

- ``steerposer/llm/generate``  GenerateRequest -> GenerateReply   steered text
- ``steerposer/llm/choose``    ChooseRequest   -> ChooseReply     option probabilities
  (length-normalised likelihood) and raw log-likelihoods; the calibrator's "log-likelihood
  of a continuation given a query under a steering setting" is ``choose`` with the
  continuations as options (``logprob_sum`` per option). A separate key rather than a
  mode of generate: its reply has a different shape and it never decodes.
- ``steerposer/llm/project``   ProjectRequest  -> ProjectReply    per-layer projections
- ``steerposer/llm/vectors``   VectorsRequest  -> VectorsReply    list / train
- ``steerposer/llm/status``    LlmStatusRequest -> LlmStatus      what it serves and has done

Steering everywhere is a :class:`Steering`: alpha per concept (summed over concepts),
optional per-concept per-layer alphas, optional layer override, optional CAST-style
condition. Layer indices: L = output of decoder block L (transformers hidden_states[L+1]).
"""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from schemas.events import ConceptName, LayerProjection, StrictModel

KEY_GENERATE = "steerposer/llm/generate"
KEY_CHOOSE = "steerposer/llm/choose"
KEY_CHOOSE_BATCH = "steerposer/llm/choose_batch"
KEY_PROJECT = "steerposer/llm/project"
KEY_VECTORS = "steerposer/llm/vectors"
KEY_STATUS = "steerposer/llm/status"



class Condition(StrictModel):
    """Steer a row only when its request is "about" a concept (CAST-style).

    The request text (not a fixed prefix) is read unsteered at ``layer``; the cosine
    between its mean hidden state there and the ``concept`` vector decides: steer when
    it is ``above`` (or ``below``) ``threshold``. Decided per request, per row.
    """

    concept: ConceptName
    layer: int | None = Field(default=None, ge=0)   # None: the first steering layer
    threshold: float = Field(default=0.0, ge=-1.0, le=1.0)
    direction: Literal["above", "below"] = "above"


class Steering(StrictModel):
    #: alpha per concept; concepts add up.
    alpha: dict[ConceptName, float] = Field(default_factory=dict)
    #: per-concept per-layer alpha; a concept listed here is steered at exactly these
    #: layers with these strengths (its ``alpha`` entry, if any, is ignored).
    layer_alpha: dict[ConceptName, dict[int, float]] = Field(default_factory=dict)
    #: steering layers for ``alpha`` (default: the service's configured layers).
    layers: list[int] | None = Field(default=None, max_length=1024)
    condition: Condition | None = None

    @model_validator(mode="after")
    def _finite(self) -> Steering:
        import math
        values = list(self.alpha.values()) + [a for d in self.layer_alpha.values() for a in d.values()]
        if any(not math.isfinite(a) for a in values):
            raise ValueError("alpha must be finite")
        return self

    def is_zero(self) -> bool:
        return (all(a == 0 for a in self.alpha.values())
                and all(a == 0 for d in self.layer_alpha.values() for a in d.values()))


class ChatMessage(StrictModel):
    role: Literal["system", "user", "assistant"]
    content: str = Field(max_length=200_000)


class GenerateRequest(StrictModel):
    """Steered generation.

    Give ``prompt`` (one row) or ``prompts`` (a batch). ``row_steering`` (one per row)
    overrides ``steering``. With ``chat`` the model's chat template wraps each prompt as
    the last user message after ``system`` and ``history``; everything before the user
    message is the cacheable prefix. Without ``chat``, ``prefix`` is raw text before each
    prompt and is the cacheable prefix (split it at a newline or space: the two pieces are
    tokenized separately). ``options`` constrains the output to exactly one of the given
    strings (a token trie). Greedy when temperature is 0 (or below 1e-3, sampling's limit).
    """

    prompt: str | None = Field(default=None, max_length=200_000)
    prompts: list[str] | None = Field(default=None, max_length=1024)
    steering: Steering = Field(default_factory=Steering)
    row_steering: list[Steering] | None = Field(default=None, max_length=1024)
    chat: bool = False
    system: str | None = Field(default=None, max_length=200_000)
    history: list[ChatMessage] = Field(default_factory=list, max_length=256)
    prefix: str | None = Field(default=None, max_length=200_000)
    max_new_tokens: int = Field(default=64, ge=1)
    temperature: float = Field(default=0.0, ge=0.0, le=10.0)
    top_p: float = Field(default=1.0, gt=0.0, le=1.0)
    top_k: int = Field(default=0, ge=0)
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1)
    stop: list[str] = Field(default_factory=list, max_length=32)
    #: A stop sequence may also begin at the end of the prompt and end in the output:
    #: with stop "\n#" after a prompt that ends in a newline, an output that begins with
    #: "#" ends at once, with no text (an LMP program's end marker as its first line).
    stop_from_prompt: bool = False
    options: list[str] | None = Field(default=None, max_length=256)
    use_prefix_cache: bool = True

    def rows(self) -> list[str]:
        if (self.prompt is None) == (self.prompts is None):
            raise ValueError("give exactly one of prompt or prompts")
        return [self.prompt] if self.prompt is not None else list(self.prompts or [])


class Generation(StrictModel):
    text: str
    finish_reason: Literal["stop", "eos", "length", "option"]
    prompt_tokens: int
    new_tokens: int
    cached_tokens: int = 0
    steered: bool = False           # False when a condition switched steering off
    #: computed once for this request and the same one sent while it was being computed
    #: (the other fields are that computation's)
    shared: bool = False


class GenerateReply(StrictModel):
    generations: list[Generation]
    model_id: str
    layers: list[int]
    seconds: float
    vector_ids: dict[str, str] = Field(default_factory=dict)
    #: What decoded the tokens (llm_steer's ``SteerEngine.decoder_id``): with the model id,
    #: it says whether another call would write the same greedy tokens. "": not told.
    decoder: str = Field(default="", max_length=200)


class ChooseRequest(StrictModel):
    """Probability of each option as the answer to ``prompt``.

    Each option's tokens follow the prompt's (options are tokenized on their own, so
    include a leading space if the prompt needs one; with ``chat`` the option is the
    assistant's reply). probability = softmax over options of the mean log-probability per
    token (length-normalised likelihood).
    """

    prompt: str = Field(max_length=200_000)
    options: list[str] = Field(min_length=1, max_length=256)
    steering: Steering = Field(default_factory=Steering)
    chat: bool = False
    system: str | None = Field(default=None, max_length=200_000)
    history: list[ChatMessage] = Field(default_factory=list, max_length=256)
    prefix: str | None = Field(default=None, max_length=200_000)
    use_prefix_cache: bool = True
    #: Who asks ("planner-r2", "calibrator"): llm_steer batches concurrent requests into
    #: one forward pass and takes them round-robin per requester (None: anonymous).
    requester: str | None = Field(default=None, max_length=64)


class OptionScore(StrictModel):
    option: str
    probability: float
    logprob_sum: float
    mean_logprob: float
    tokens: int


class ChooseReply(StrictModel):
    options: dict[str, float]
    scores: list[OptionScore]
    model_id: str
    steered: bool = False
    seconds: float
    vector_ids: dict[str, str] = Field(default_factory=dict)


class ChooseRow(StrictModel):
    """One row of a :class:`ChooseBatchRequest`: its own prompt, options and steering."""

    prompt: str = Field(max_length=200_000)
    options: list[str] = Field(min_length=1, max_length=256)
    steering: Steering = Field(default_factory=Steering)


class ChooseBatchRequest(StrictModel):
    """Many ``choose`` rows in one forward pass (same frame, same number of options).

    Each row's result equals a :class:`ChooseRequest` of that row alone. The decision
    LMP sends one row per order of the scene's objects (order debiasing) and the
    calibrator one per candidate alpha.
    """

    rows: list[ChooseRow] = Field(min_length=1, max_length=256)
    chat: bool = False
    system: str | None = Field(default=None, max_length=200_000)
    history: list[ChatMessage] = Field(default_factory=list, max_length=256)
    prefix: str | None = Field(default=None, max_length=200_000)
    use_prefix_cache: bool = True
    #: Who asks ("planner-r2", "calibrator"): llm_steer batches concurrent requests into
    #: one forward pass and takes them round-robin per requester (None: anonymous).
    requester: str | None = Field(default=None, max_length=64)


class ChooseBatchReply(StrictModel):
    results: list[ChooseReply]
    model_id: str
    seconds: float


class ProjectItem(StrictModel):
    """A text to project: ``query`` followed by ``continuation`` (may be empty)."""

    query: str = Field(max_length=200_000)
    continuation: str = Field(default="", max_length=200_000)


class ProjectRequest(StrictModel):
    items: list[ProjectItem] = Field(min_length=1, max_length=4096)
    concepts: list[ConceptName] = Field(min_length=1, max_length=64)
    #: token position; None: each vector's own training position.
    token_position: Literal["last", "mean_continuation"] | None = None
    layers: list[int] | None = Field(default=None, max_length=1024)   # None: all layers


class ConceptProjection(StrictModel):
    concept: ConceptName
    vector_id: str
    token_position: str
    layers: list[LayerProjection]


class ProjectedItem(StrictModel):
    projections: list[ConceptProjection]


class ProjectReply(StrictModel):
    items: list[ProjectedItem]
    model_id: str
    seconds: float


class VectorInfo(StrictModel):
    concept: ConceptName
    vector_id: str
    path: str
    method: str
    token_position: str
    pairing: str = "matched"
    model_id: str
    num_layers: int
    hidden_size: int
    n_pairs: int
    dataset_hash: str
    explained_variance: list[float]
    steering_layers: list[int]
    scales: list[float] = Field(default_factory=list)


class ContrastPairModel(StrictModel):
    input: str = Field(min_length=1, max_length=20_000)
    compliant_continuation: str = Field(min_length=1, max_length=20_000)
    non_compliant_continuation: str = Field(min_length=1, max_length=20_000)


class VectorsRequest(StrictModel):
    """``list`` the vectors, or ``train`` one from inline ``pairs`` (what the CLI sends) or
    a dataset file the service holds: ``dataset_path`` must lie under the service's
    ``<data_dir>/datasets/`` or the project's ``datasets/concepts/`` (any other path is
    refused: a bus client may not make the service read its files). ``train_builtin``
    trains a built-in concept from its own datasets, exactly as a first start does."""

    action: Literal["list", "train", "train_builtin"] = "list"
    concept: ConceptName | None = None
    dataset_path: str | None = Field(default=None, max_length=4096)
    pairs: list[ContrastPairModel] | None = Field(default=None, max_length=100_000)
    #: Where inline pairs came from (the client's file name), kept as the vector's label.
    dataset_name: str | None = Field(default=None, max_length=1000)
    method: Literal["pca", "mean_diff"] = "pca"
    token_position: Literal["last", "mean_continuation"] = "last"
    pairing: Literal["matched", "all"] = "matched"


class VectorsReply(StrictModel):
    vectors: list[VectorInfo]
    errors: dict[str, str] = Field(default_factory=dict)
    trained: VectorInfo | None = None
    model_id: str
    #: As in :class:`GenerateReply` (a cheap way to ask which model and decoder serve).
    decoder: str = Field(default="", max_length=200)


class LlmStatusRequest(StrictModel):
    pass


class ResultCounts(StrictModel):
    """Where the results of one kind came from since llm_steer started."""

    #: found in memory (the choice cache; projections have none)
    memory: int = 0
    #: read from the result store on disk (``STEERPOSER_LLM_RESULT_STORE``)
    store: int = 0
    #: computed by the model
    computed: int = 0


class LlmStatus(StrictModel):
    """What llm_steer serves and what it has done since it started (``steerposer status``;
    ``steerposer eval`` keeps it in its report: a repeat run reads most of its rows)."""

    model_id: str
    decoder: str = Field(default="", max_length=200)
    #: concept -> vector id of the vectors it steers with
    vectors: dict[str, str] = Field(default_factory=dict)
    steering_layers: list[int] = Field(default_factory=list)
    up_seconds: float = Field(ge=0)
    #: requests answered (or failed) per key: generate, choose, choose_batch, project, vectors
    requests: dict[str, int] = Field(default_factory=dict)
    #: choose rows (a decision is one row per listing order and steering)
    choice_rows: ResultCounts = Field(default_factory=ResultCounts)
    #: per-layer projections of a text onto a concept (one per text and concept)
    projections: ResultCounts = Field(default_factory=ResultCounts)
    #: where the result stores are (None: off)
    result_store: str | None = None
    forward_passes: int = 0
