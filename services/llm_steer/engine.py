"""The steering engine: one loaded model with its vectors, serving every llm_steer call.

It is the service's core and usable without the bus (tests, the CLI's in-process mode,
benchmarks). One lock serialises model use: a 135M model on two cores gains nothing from
concurrent forwards, and it keeps the hooks of two requests from ever overlapping.

Decoding is our own loop over the model's forward (not ``model.generate``) so that we own
the things steering must get right: per-row alphas, explicit position ids under left
padding and prefix caches, stop sequences, the options trie, and logits processors.

The prefix cache, ``choose``, ``project``, conditions and extraction run on the float32
transformers model. generate's tokens run on
:class:`services.llm_steer.fast_decode.FastDecoder` (4-bit weights, bfloat16 ones for
passes of many tokens where the CPU has AMX or AVX512-BF16, a static KV cache) when
``STEERPOSER_LLM_DECODER=int4`` (the default) and the model allows it: the steps after
the prompt, and the prompt itself after the cached prefix (``STEERPOSER_LLM_FAST_PREFILL``, with bfloat16 passes only); otherwise
they run on the float32 model too. Both take the same steering plan (docs/steering.md,
"Fast decoding").
"""
from __future__ import annotations

import contextlib
import copy
import hashlib
import inspect
import json
import logging
import math
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import torch

from schemas.events import LayerProjection
from schemas.llm import (
    ChatMessage,
    ConceptProjection,
    Generation,
    OptionScore,
    ProjectedItem,
    ProjectItem,
    Steering,
    VectorInfo,
)
from services.llm_steer import compute_thread
from services.llm_steer import extraction as extraction_module
from services.llm_steer import model_loading as model_loading_module
from services.llm_steer import steering as steering_module
from services.llm_steer import vectors as vectors_module
from services.llm_steer.compute_thread import computes
from services.llm_steer.drafts import Reference, renamed_reference
from services.llm_steer.drafts import lookup_draft as _lookup_draft
from services.llm_steer.errors import LlmError
from services.llm_steer.extraction import (
    TOKEN_POSITIONS,
    PieceIds,
    extract_hidden,
    extract_hidden_at,
    joiner,
    mean_token_norms,
    tokenize_pair,
)
from services.llm_steer.fast_decode import FastDecoder, FastKV, build_fast_decoder
from services.llm_steer.generation_job import GenerationJob
from services.llm_steer.model_loading import LoadedModel, load_model
from services.llm_steer.result_store import ResultStore
from services.llm_steer.settings import BUILTIN_CONCEPTS, BUILTIN_DATASETS, LlmSteerSettings
from services.llm_steer.steering import (
    SteeringPlan,
    steering_key,
    validate_steering,
)
from services.llm_steer.vectors import (
    ContrastPair,
    DatasetError,
    SteeringVector,
    VectorError,
    load_all,
    load_dataset,
    load_vector,
    save_vector,
    train_vector,
    vector_paths,
)
from spine.settings import CommonSettings

log = logging.getLogger("steerposer.llm_steer.engine")


def _source_digest(*paths: str | None) -> str:
    """SHA-256 of these source files' bytes, in order: what a cached result was computed
    with (an edit of any of them makes the results kept before it another code's)."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(Path(str(path)).read_bytes())
    return digest.hexdigest()


#: The code a stored choose row's numbers come from (services/llm_steer/result_store.py),
#: and a stored projection's (the hidden states are extraction's).
_CHOOSE_CODE_DIGEST = _source_digest(__file__, steering_module.__file__,
                                     model_loading_module.__file__)
_PROJECT_CODE_DIGEST = _source_digest(__file__, extraction_module.__file__,
                                      model_loading_module.__file__)

#: Temperatures below this decode greedily: that is sampling's limit as the temperature
#: goes to 0, and logits divided by 1e-308 overflow to inf (softmax gives NaN).
GREEDY_BELOW_TEMPERATURE = 1e-3

def builtin_dataset(concept: str) -> tuple[list[ContrastPair], str, list[Path]]:
    """A built-in concept's pairs: ``<concept>.json`` (narrative sentences) plus, where it
    exists, ``<concept>.decision.json`` (pairs in the decision LMP's format; see
    datasets/concepts/make_decision_pairs.py). The digest covers both files."""
    paths = [BUILTIN_DATASETS / f"{concept}.json"]
    extra = BUILTIN_DATASETS / f"{concept}.decision.json"
    if extra.is_file():
        paths.append(extra)
    pairs: list[ContrastPair] = []
    digests = []
    for path in paths:
        part, digest = load_dataset(path)
        pairs.extend(part)
        digests.append(digest)
    digest = digests[0] if len(digests) == 1 else hashlib.sha256(
        "+".join(digests).encode()).hexdigest()
    return pairs, digest, paths


def _stale_builtin(vector: SteeringVector, position: str) -> bool:
    """Trained the built-in way (pca, matched, ``position``) from the built-in dataset
    files (by name: the repository may have moved), whose content has changed since. A
    vector trained on a user's own file, or another way, is never stale: it is the
    user's."""
    names = [Path(p).name for p in str(vector.meta.get("dataset_path") or "").split(",") if p]
    concept, meta = vector.concept, vector.meta
    if not names or not set(names) <= {f"{concept}.json", f"{concept}.decision.json"}:
        return False
    if (meta.get("method"), meta.get("pairing"), meta.get("token_position")) != \
            ("pca", "matched", position):
        return False
    try:
        digest = builtin_dataset(concept)[1]
    except (DatasetError, OSError):
        return False
    return vector.meta.get("dataset_hash") != digest


#: HF-style logits processor: (input_ids [B, T], scores [B, V]) -> scores [B, V].
LogitsProcessor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

_CHAT_SENTINEL = "\u2063STEERPOSER_USER_CONTENT\u2063"


def _stopped_text(tok, generated: list[int], stop: list[str], lead: str = "") -> str | None:
    """The decoded text up to the earliest stop sequence in it, or None if none occurs.

    ``lead``: the prompt's last characters; a stop sequence may begin in them and end in
    the text (then the text is cut at its start: nothing of it is kept)."""
    text = lead + tok.decode(generated, skip_special_tokens=True)
    # only matches that end after the lead: a stop wholly inside the prompt is not one
    found = [i for s in stop if (i := text.find(s, max(0, len(lead) - len(s) + 1))) >= 0]
    if not found:
        return None
    return text[len(lead):max(min(found), len(lead))]


@dataclass
class ChoiceResult:
    options: dict[str, float]
    scores: list[OptionScore]
    steered: bool


def _private_copy(cache):
    """A copy of a KV cache that the caller may extend without touching the original.

    transformers' DynamicCache never writes into its tensors: ``update`` rebinds each
    layer's keys/values to ``torch.cat([...])`` and crop/repeat rebind too. So copying the
    container and its layer objects, sharing the tensors, is enough, and it saves copying
    ~46 KB per token of prefix (120 MB at 2.7k tokens) on every warm call. Any other
    cache type (static, sliding window, quantized: they write in place) is deep-copied.
    """
    try:
        from transformers.cache_utils import DynamicCache, DynamicLayer
    except ImportError:                        # older transformers: no layer objects
        return copy.deepcopy(cache)
    layers = getattr(cache, "layers", None)
    if type(cache) is DynamicCache and layers is not None and all(
            type(layer) is DynamicLayer for layer in layers):
        new = copy.copy(cache)
        new.layers = [copy.copy(layer) for layer in layers]
        return new
    return copy.deepcopy(cache)


class _SharedBelow:
    """Rows that are the same below the first steered block, run there once each.

    ``rows``: the distinct rows (indices into the batch); ``spread``: per row of the
    batch, its distinct row's place in ``rows``. Blocks below ``first`` see the distinct
    rows only, and their KV layers hold them only during the pass; the first steered block
    widens its input (and the mask and positions the model hands every block) to the
    whole batch, and the KV layers below are widened after the pass.
    """

    def __init__(self, first: int, rows: list[int], spread: list[int]):
        self.first = first
        self.rows = torch.tensor(rows)
        self.spread = torch.tensor(spread)
        self.n = len(spread)

    @classmethod
    def of(cls, row_keys: Sequence[Hashable], plan: SteeringPlan, cache) -> _SharedBelow | None:
        if not plan.offsets:
            return None
        rows, spread = _distinct_rows(row_keys)
        if len(rows) == len(spread):
            return None
        if cache is not None and not _layered(cache):
            return None                  # a cache whose layers cannot be narrowed one by one
        return cls(min(plan.offsets), rows, spread)

    def narrow(self, cache) -> None:
        if cache is not None:
            for layer in cache.layers[:self.first]:
                layer.batch_select_indices(self.rows)

    def widen(self, cache) -> None:
        if cache is not None:
            for layer in cache.layers[:self.first]:
                layer.batch_select_indices(self.spread)

    def _wide(self, value):
        if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape[0] == len(self.rows) \
                and value.shape[0] != self.n:
            return value.index_select(0, self.spread)
        if isinstance(value, tuple):
            return tuple(self._wide(v) for v in value)
        return value

    @contextlib.contextmanager
    def applied(self, blocks: torch.nn.ModuleList) -> Iterator[None]:
        def widen_inputs(_module, args, kwargs):
            return (tuple(self._wide(a) for a in args),
                    {k: self._wide(v) if k in ("hidden_states", "attention_mask",
                                               "position_embeddings", "position_ids") else v
                     for k, v in kwargs.items()})
        handles = [block.register_forward_pre_hook(widen_inputs, with_kwargs=True)
                   for block in blocks[self.first:]]
        try:
            yield
        finally:
            for h in handles:
                h.remove()


def _distinct_rows(keys: Sequence[Hashable]) -> tuple[list[int], list[int]]:
    """(the first row of each distinct key, in order; per row, its key's place there)."""
    place: dict[Hashable, int] = {}
    firsts: list[int] = []
    spread = []
    for i, key in enumerate(keys):
        if key not in place:
            place[key] = len(firsts)
            firsts.append(i)
        spread.append(place[key])
    return firsts, spread


def _layered(cache) -> bool:
    layers = getattr(cache, "layers", None)
    return layers is not None and all(hasattr(layer, "batch_select_indices") for layer in layers)


class _Lru:
    """An LRU of at most ``capacity`` entries (0: keeps nothing) that counts its hits."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._entries: OrderedDict[tuple, object] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def _get(self, key: tuple):
        entry = self._entries.get(key) if self.capacity > 0 else None
        if entry is None:
            self.misses += 1
            return None
        self._entries.move_to_end(key)
        self.hits += 1
        return entry

    def _put(self, key: tuple, value) -> None:
        if self.capacity <= 0:
            return
        self._entries[key] = value
        self._entries.move_to_end(key)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)


class ChoiceCache(_Lru):
    """choose rows' results, keyed on everything that decides them (see
    ``LlmSteerSettings.choose_cache_rows``). Results are immutable once made. With a
    ``store``, what memory lacks is looked up on disk and what is made is kept there too
    (``LlmSteerSettings.result_store``); capacity 0 turns both off."""

    def __init__(self, capacity: int, store: ResultStore | None = None):
        super().__init__(capacity)
        self.store = store
        #: rows read from the store, and rows computed (put here): with ``hits`` (memory),
        #: where every row came from (``steerposer status``)
        self.store_hits = 0
        self.computed = 0

    def get(self, key: tuple) -> ChoiceResult | None:
        return self._get(key)

    def put(self, key: tuple, result: ChoiceResult) -> None:
        self._put(key, result)

    def get_many(self, keys: Sequence[tuple]) -> list[ChoiceResult | None]:
        known = [self._get(key) for key in keys]
        missing = [i for i, result in enumerate(known) if result is None]
        if missing and self.store is not None and self.capacity > 0:
            for i, stored in zip(missing, self.store.get_many([keys[i] for i in missing])):
                result = _choice_from_json(stored) if stored is not None else None
                if result is not None:
                    known[i] = result
                    self._put(keys[i], result)
                    self.store_hits += 1
        return known

    def put_many(self, items: Sequence[tuple[tuple, ChoiceResult]]) -> None:
        self.computed += len(items)
        for key, result in items:
            self._put(key, result)
        if self.store is not None and self.capacity > 0:
            self.store.put_many([(key, _choice_to_json(result)) for key, result in items])


def _projection_from_json(data) -> ConceptProjection | None:
    if data is None:
        return None
    try:
        return ConceptProjection.model_validate(data)
    except ValueError:                  # a row of another shape: computed again
        return None


def _choice_to_json(result: ChoiceResult) -> dict:
    return {"options": result.options, "scores": [s.model_dump() for s in result.scores],
            "steered": result.steered}


def _choice_from_json(data) -> ChoiceResult | None:
    try:
        return ChoiceResult(options={str(k): float(v) for k, v in data["options"].items()},
                            scores=[OptionScore.model_validate(s) for s in data["scores"]],
                            steered=bool(data["steered"]))
    except (KeyError, TypeError, AttributeError, ValueError):   # a row of another shape
        return None


def _generation_key(prompts: Sequence[str], steering, kw: dict) -> tuple | None:
    """Everything a generate call says, its defaults filled in from
    :meth:`SteerEngine._generate`'s signature, or None for one that shares no answer:
    sampled, with logits processors (code, not data), or asking for a fresh computation
    (``use_prefix_cache`` false). What the engine holds (vectors, settings) is the same
    for calls that overlap in time."""
    try:
        bound = inspect.signature(SteerEngine._generate).bind(None, prompts, steering, **kw)
    except TypeError:            # not a call _generate takes: let it say so
        return None
    bound.apply_defaults()
    args = {k: v for k, v in bound.arguments.items() if k != "self"}
    if (args["temperature"] >= GREEDY_BELOW_TEMPERATURE or args["logits_processors"]
            or not args["use_prefix_cache"]):
        return None

    def plain(value):
        if isinstance(value, (Steering, ChatMessage)):
            return value.model_dump_json()
        if isinstance(value, (list, tuple)):
            return tuple(plain(v) for v in value)
        return value

    key = tuple(sorted((k, plain(v)) for k, v in args.items()))
    try:
        hash(key)
    except TypeError:            # an argument of a kind this does not know: compute it
        return None
    return key


#: the second item of a PrefixCache key: every row steered alike, or not
ONE_STEERING, ROWS_STEERED_APART = "one steering", "rows steered apart"


class PrefixCache:
    """Prefix KV states keyed on (prefix token ids, steering of each row).

    Steering changes the keys and values a prefix leaves in the cache, so the same text
    under another alpha is another entry. Entries are never handed out: callers get a
    private copy (:func:`_private_copy`), because decoding extends a cache.

    States of one steering for every row (the code LMPs' few-shot prefixes, a generate)
    and states of rows steered differently (a decision, a piece of a decision curve)
    are kept apart, each with its own capacity: a curve is cut in pieces of a dozen
    rows, each an entry, and one curve's pieces would otherwise push every code prefix
    out (the next new request then computes its 1-2k tokens of examples again).
    """

    def __init__(self, capacity: int, mixed_capacity: int | None = None):
        self.uniform = _Lru(capacity)
        self.mixed = _Lru(capacity if mixed_capacity is None else mixed_capacity)

    def _part(self, key: tuple) -> _Lru:
        return self.mixed if key[1] == ROWS_STEERED_APART else self.uniform

    def get(self, key: tuple):
        entry = self._part(key)._get(key)
        return None if entry is None else _private_copy(entry)

    def put(self, key: tuple, cache) -> None:
        part = self._part(key)
        if part.capacity > 0:
            part._put(key, _private_copy(cache))

    @property
    def hits(self) -> int:
        return self.uniform.hits + self.mixed.hits

    @property
    def misses(self) -> int:
        return self.uniform.misses + self.mixed.misses

    def clear(self) -> None:
        self.uniform.clear()
        self.mixed.clear()

    def __len__(self) -> int:
        return len(self.uniform) + len(self.mixed)


class _FloatSteps:
    """Decode steps on the float32 transformers model, extending its KV cache."""

    def __init__(self, engine: SteerEngine, cache, mask: torch.Tensor, plan: SteeringPlan):
        self.engine, self.cache, self.mask, self.plan = engine, cache, mask, plan

    def step(self, ids: torch.Tensor, positions: torch.Tensor, last_only: bool = True,
             picks_only: bool = False) -> torch.Tensor:
        """Logits [B, T or 1, V] (float32) of ``ids`` [B, T] at ``positions``.
        (``picks_only``: the caller takes only argmaxes; nothing changes here.)"""
        n, t = ids.shape
        self.mask = torch.cat([self.mask, torch.ones((n, t), dtype=torch.long)], 1)
        logits, self.cache = self.engine._forward(ids, self.mask, positions, self.cache,
                                                  self.plan, logits_last_only=last_only)
        return logits.float()

    def crop(self, drop: int) -> None:
        """Forget the last ``drop`` tokens (a rejected lookup draft)."""
        # A negative count means "remove this many" in every transformers version.
        self.cache.crop(-drop)
        self.mask = self.mask[:, :-drop]


class _FastSteps:
    """Decode steps on the FastDecoder, from a copy of the prefill's KV state (or from a
    ready FastKV: ``kv``, when the fast decoder ran the prompt too)."""

    def __init__(self, engine: SteerEngine, fast: FastDecoder, cache, mask: torch.Tensor,
                 plan: SteeringPlan, new_tokens: int, kv: FastKV | None = None):
        self.engine, self.fast = engine, fast
        self.kv = kv if kv is not None else fast.kv_from_cache(
            cache, mask, mask.shape[1] + new_tokens + 1)
        self.offsets = {layer: t.float() for layer, t in plan.offsets.items()}

    def step(self, ids: torch.Tensor, positions: torch.Tensor, last_only: bool = True,
             picks_only: bool = False) -> torch.Tensor:
        if self.engine.stopping.is_set():
            raise LlmError("stopping", "llm_steer is stopping")
        return self.fast.forward(ids, positions, self.kv, self.offsets, last_only=last_only,
                                 picks_only=picks_only)

    def crop(self, drop: int) -> None:
        self.kv.crop(self.kv.length - drop)


class SteerEngine:
    @computes
    def __init__(self, settings: LlmSteerSettings | None = None,
                 common: CommonSettings | None = None, lm: LoadedModel | None = None):
        self.settings = settings or LlmSteerSettings()
        self.common = common or CommonSettings()
        if self.settings.threads:
            torch.set_num_threads(self.settings.threads)
        self.models_dir = Path(self.settings.model_cache_dir) if self.settings.model_cache_dir \
            else self.common.data_dir / "models"
        self.lm = lm or load_model(self.settings.model, self.models_dir, self.settings.dtype)
        self.layers = self.settings.steering_layers(self.lm.num_layers)
        self.vectors_dir = self.common.data_dir / "vectors"
        self.vectors: dict[str, SteeringVector] = {}
        self.vector_errors: dict[str, str] = {}
        self.lock = threading.RLock()
        #: Set when the service stops: the next forward pass raises LlmError("stopping"),
        #: so a generation in progress ends within one step (llm_steer's stop waits for it).
        self.stopping = threading.Event()
        self.prefix_cache = PrefixCache(self.settings.prefix_cache_entries,
                                        self.settings.prefix_cache_mixed_entries)
        self.choice_cache = ChoiceCache(self.settings.choose_cache_rows)
        #: greedy generate requests being computed (or queued), by what they ask
        self._in_flight: dict[tuple, Future] = {}
        self._in_flight_lock = threading.Lock()
        #: forward passes of the float32 model so far (prefill, options, prefix): what
        #: the fleet's batching saves is counted here (tests, bench/bench_fleet.py)
        self.forward_passes = 0
        forward_params = inspect.signature(self.lm.model.forward).parameters
        # transformers 5 renamed past_key_values to cache; support both spellings.
        self._cache_kw = "cache" if "cache" in forward_params else "past_key_values"
        self._eos_ids = self._eos_token_ids()
        self.scales = self._layer_scales()
        #: project's results on disk (None: off); the choose rows' store is the cache's
        self.projection_store: ResultStore | None = None
        #: projections read from that store, and computed (``steerposer status``)
        self.projections_from_store = 0
        self.projections_computed = 0
        if self.settings.result_store:
            self.choice_cache.store = ResultStore(
                self._model_cache_dir() / "choices.sqlite3", self._choice_identity())
            self.projection_store = ResultStore(
                self._model_cache_dir() / "projections.sqlite3", self._projection_identity())
        self.fast: FastDecoder | None = None
        #: Why decode steps run on the float32 model ("" when the fast decoder serves).
        self.fast_reason = "STEERPOSER_LLM_DECODER=float32"
        if self.settings.decoder == "int4":
            if self.lm.dtype != torch.float32:
                self.fast_reason = f"the model is loaded as {self.lm.dtype}, not float32"
            else:
                self.fast, self.fast_reason = build_fast_decoder(
                    self.lm.model, self.settings.bf16_tokens,
                    getattr(torch, self.settings.fast_kv_dtype))
        if self.fast is None:
            log.info("decoding with the float32 model: %s", self.fast_reason)
        self.reload_vectors()

    @property
    def draft_by_match(self) -> bool:
        """Whether lookup drafts are as long as their match (``lookup_draft``): by
        default wherever the fast decoder serves. Its passes cost more with more tokens
        (the int4 kernel's grow with every token; with bfloat16 passes a 6-token one
        costs 2.2x a 1-token one), so a long draft cut short pays for its length. The
        float32 decoder's passes cost about the same at 1 and 17 tokens: fixed drafts."""
        mode = self.settings.lookup_draft
        if mode != "auto":
            return mode == "by_match"
        return self.fast is not None

    @property
    def decoder_id(self) -> str:
        """What decodes generate's tokens, as far as it changes their arithmetic. Two
        engines with the same model and this id write the same greedy tokens for the same
        prompt and steering; the planner keys its saved programs on it.

        On the fast decoder the draft rule is part of it: a lookup draft's verification
        pass runs in the int4 kernel below ``bf16_tokens`` tokens and in bfloat16 from
        there, so which pass computed a token can flip a near-tie (1 of 78 recorded LMP
        calls wrote other code with fixed drafts than with drafts by match;
        bench/bench_lookup_drafts.py). On the float32 decoder lookup is exact."""
        fast = self.fast
        if fast is None:
            return "float32"
        prompt = "fast" if self.settings.fast_prefill and fast.bf16_tokens > 0 else "float32"
        lookup = self.settings.lookup_tokens
        drafts = ("none" if lookup <= 0 else
                  f"{'by-match' if self.draft_by_match else 'fixed'}-{lookup}"
                  f"-ngram{self.settings.lookup_ngram}"
                  f"{'-renamed' if self.settings.lookup_rename else ''}")
        return (f"int4/bf16-from-{fast.bf16_tokens}/kv-{str(fast.kv_dtype).removeprefix('torch.')}"
                f"/prompt-{prompt}/drafts-{drafts}")

    # ------------------------------------------------------------------ setup
    def _eos_token_ids(self) -> set[int]:
        ids: set[int] = set()
        tok = self.lm.tokenizer
        if tok.eos_token_id is not None:
            ids.add(int(tok.eos_token_id))
        gen = getattr(self.lm.model, "generation_config", None)
        eos = getattr(gen, "eos_token_id", None)
        if isinstance(eos, int):
            ids.add(eos)
        elif isinstance(eos, (list, tuple)):
            ids.update(int(e) for e in eos)
        return ids

    def _model_cache_dir(self) -> Path:
        safe = self.lm.model_id.replace("@", "-").replace("/", "_")
        # Beside the model cache: the norms are a property of the model, not of a run.
        return self.models_dir / "stats" / safe

    @property
    def result_store_dir(self) -> Path | None:
        """The folder of the result stores (None: they are off)."""
        return self._model_cache_dir() if self.projection_store is not None else None

    def _store_identity(self, code: str, **more) -> str:
        """What decides a stored result's numbers besides its key: the model, its weights'
        dtype, torch's version, the code that computes it, and ``more``."""
        return json.dumps({"model": self.lm.model_id, "dtype": str(self.lm.dtype),
                           "layers": self.lm.num_layers, "torch": torch.__version__,
                           "code": code, **more}, sort_keys=True)

    def _choice_identity(self) -> str:
        """A choose row's: its steering is scaled by the layer scales too."""
        return self._store_identity(_CHOOSE_CODE_DIGEST, scales=self.scales)

    def _projection_identity(self) -> str:
        """A projection's (the vector id in its key names the vector)."""
        return self._store_identity(_PROJECT_CODE_DIGEST)

    def _layer_scales(self) -> list[float]:
        """s_L = scale_factor * mean |h_L|, the norms measured once per model and cached.

        The norms are measured on the built-in concept files, so the cache keeps their
        digest and a changed file (eco.json rebuilt) measures them again: every data dir
        of one version then steers with the same scales a fresh clone does."""
        path = self._model_cache_dir() / "layer_norms.json"
        pairs, digest = self._calibration_pairs()
        norms = None
        if path.is_file():
            try:
                data = json.loads(path.read_text())
                if (data.get("model_id") == self.lm.model_id
                        and len(data["norms"]) == self.lm.num_layers
                        and data.get("texts_digest") == digest):
                    norms = data["norms"]
            except (json.JSONDecodeError, KeyError, TypeError):
                norms = None
        if norms is None:
            texts = [tokenize_pair(self.lm.tokenizer, p.input, c)
                     for p in pairs for c in (p.compliant, p.non_compliant)]
            norms = mean_token_norms(self.lm, texts, batch_size=self.settings.extraction_batch_size)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"model_id": self.lm.model_id, "norms": norms,
                                        "texts": len(texts), "texts_digest": digest}, indent=2))
        self.layer_norms = [float(n) for n in norms]
        return [self.settings.scale_factor * n for n in self.layer_norms]

    @staticmethod
    def _calibration_pairs() -> tuple[list[ContrastPair], str]:
        """The built-in ``<concept>.json`` files' pairs, and one digest of their bytes."""
        pairs: list[ContrastPair] = []
        digests: list[str] = []
        for concept in BUILTIN_CONCEPTS:
            path = BUILTIN_DATASETS / f"{concept}.json"
            if path.is_file():
                part, digest = load_dataset(path)
                pairs.extend(part)
                digests.append(digest)
        if not pairs:
            raise LlmError("no_calibration_data", f"no concept datasets under {BUILTIN_DATASETS}")
        return pairs, hashlib.sha256("+".join(digests).encode()).hexdigest()[:16]

    @computes
    def reload_vectors(self) -> None:
        vectors, errors = load_all(self.vectors_dir)
        for concept, v in list(vectors.items()):
            if v.meta.get("model_id") != self.lm.model_id or v.num_layers != self.lm.num_layers:
                errors[concept] = (f"vector {concept} was trained on {v.meta.get('model_id')}, "
                                   f"not the loaded {self.lm.model_id}; retrain it")
                del vectors[concept]
        with self.lock:
            self.vectors, self.vector_errors = vectors, errors
            self.prefix_cache.clear()
            self.choice_cache.clear()

    # ------------------------------------------------------------------ vectors
    def vector_info(self, vector: SteeringVector) -> VectorInfo:
        m = vector.meta
        return VectorInfo(
            concept=vector.concept, vector_id=vector.vector_id,
            path=str(vector_paths(self.vectors_dir, vector.concept)[0]), method=m["method"],
            token_position=m["token_position"], pairing=m.get("pairing", "matched"),
            model_id=m["model_id"], num_layers=m["num_layers"], hidden_size=m["hidden_size"],
            n_pairs=m["n_pairs"], dataset_hash=m["dataset_hash"],
            explained_variance=m.get("explained_variance", []), steering_layers=self.layers,
            scales=self.scales)

    def list_vectors(self) -> list[VectorInfo]:
        return [self.vector_info(v) for _, v in sorted(self.vectors.items())]

    @computes
    def train(self, concept: str, pairs: Sequence[ContrastPair], *, method: str = "pca",
              position: str = "last", pairing: str = "matched", dataset_hash: str | None = None,
              dataset_path: str | None = None, progress: bool = False) -> SteeringVector:
        with self.lock:
            vector = train_vector(self.lm, concept, pairs, method=method, position=position,
                                  pairing=pairing, batch_size=self.settings.extraction_batch_size,
                                  dataset_hash=dataset_hash, dataset_path=dataset_path,
                                  progress=progress)
            self._install(vector)
        return vector

    def _install(self, vector: SteeringVector) -> None:
        """Make ``vector`` its concept's: saved in the data dir, steering from now on."""
        with self.lock:
            save_vector(vector, self.vectors_dir)
            self.vectors[vector.concept] = vector
            self.vector_errors.pop(vector.concept, None)
            self.prefix_cache.clear()
            self.choice_cache.clear()

    def missing_builtin_concepts(self) -> list[str]:
        """Built-in concepts without a vector, or whose vector was trained on another
        version of the shipped dataset (e.g. eco.json rebuilt by its generator): a data
        dir from before a dataset change would otherwise keep steering with the old one."""
        return [c for c in BUILTIN_CONCEPTS
                if c not in self.vectors
                or _stale_builtin(self.vectors[c], self.settings.builtin_token_position)]

    def train_builtin(self, concepts: Sequence[str] | None = None, progress: bool = True,
                      *, cached: bool = True) -> list[SteeringVector]:
        """Train the built-in concepts' vectors (all of them by default). ``cached``: take
        one that this model already gave on this dataset, in this way, in another data
        dir (:meth:`builtin_cache_path`) instead of training it again."""
        out = []
        for concept in concepts if concepts is not None else BUILTIN_CONCEPTS:
            pairs, digest, paths = builtin_dataset(concept)
            dataset_path = ",".join(str(p) for p in paths)
            cache = self.builtin_cache_path(concept, digest)
            vector = self._from_cache(cache, dataset_path) if cached and cache else None
            if vector is None:
                vector = self.train(concept, pairs, dataset_hash=digest,
                                    position=self.settings.builtin_token_position,
                                    dataset_path=dataset_path, progress=progress)
                if cache:
                    self._to_cache(vector, cache)
            out.append(vector)
        return out

    def builtin_cache_path(self, concept: str, digest: str) -> Path | None:
        """Where a built-in vector of this model is kept across data dirs: beside the
        model's cached norms, named by what decides its numbers (the dataset's digest, the
        token position, the extraction batch, the weights' dtype, the extraction code and
        torch's version).
        None when ``vector_cache`` is off."""
        if not self.settings.vector_cache:
            return None
        code = _source_digest(extraction_module.__file__, vectors_module.__file__)
        key = hashlib.sha256(json.dumps({
            "dataset": digest, "position": self.settings.builtin_token_position,
            "method": "pca", "pairing": "matched",
            "batch": self.settings.extraction_batch_size, "dtype": self.settings.dtype,
            "code": code, "torch": torch.__version__},
            sort_keys=True).encode()).hexdigest()[:16]
        return self._model_cache_dir() / "vectors" / f"{concept}-{key}.safetensors"

    def _from_cache(self, path: Path, dataset_path: str) -> SteeringVector | None:
        if not path.is_file():
            return None
        try:
            vector = load_vector(path)
        except VectorError as e:   # a torn or foreign file: train instead, and replace it
            log.warning("built-in vector cache %s unreadable (%s); training instead", path, e)
            return None
        if vector.meta.get("model_id") != self.lm.model_id:
            return None
        vector.meta.update(dataset_path=dataset_path, cached_from=str(path))
        self._install(vector)
        log.info("%s vector %s from the cache %s (trained %s)", vector.concept,
                 vector.vector_id, path.parent, vector.meta.get("created_at"))
        return vector

    def _to_cache(self, vector: SteeringVector, path: Path) -> None:
        """Best effort: a cache that cannot be written only costs the next data dir a
        training."""
        try:
            # save_vector names the files by concept, the cache by concept and key: write
            # them apart, then rename (the sidecar first: a reader checks both anyway)
            tmp = path.parent / f".{path.stem}.{os.getpid()}.tmp"
            save_vector(vector, tmp)
            tensors, sidecar = vector_paths(tmp, vector.concept)
            os.replace(sidecar, path.with_suffix(".json"))
            os.replace(tensors, path)
            tmp.rmdir()
        except OSError as e:
            log.warning("could not cache the %s vector in %s: %s", vector.concept, path.parent, e)

    # ------------------------------------------------------------------ checks
    def check_steering(self, steering: Steering | None) -> None:
        if steering is not None:
            validate_steering(steering, self.vectors, self.lm.num_layers, self.settings.alpha_limit)

    def _token_limit(self, new_tokens: int = 0) -> int:
        return min(self.settings.max_prompt_tokens, self.lm.max_positions - new_tokens)

    # ------------------------------------------------------------------ prompts
    def _encode(self, prompts: Sequence[str], chat: bool, system: str | None,
                history: Sequence[ChatMessage], prefix: str | None
                ) -> tuple[list[int], list[list[int]], list[list[int]]]:
        """(shared prefix ids, each row's ids after the prefix, each row's request-only ids).

        The request-only ids are what a condition reads (the user's text, not the frame).
        """
        tok = self.lm.tokenizer
        for i, p in enumerate(prompts):
            if not p or not p.strip():
                raise LlmError("empty_prompt", f"prompt {i} is empty")
        if chat:
            if prefix:
                raise LlmError("bad_request", "prefix is for raw prompts; with chat, the system "
                                              "message and history are the cached prefix")
            if not self.lm.has_chat_template:
                raise LlmError("no_chat_template", f"{self.lm.name} has no chat template")
            messages = ([{"role": "system", "content": system}] if system else []) + \
                [m.model_dump() for m in history]
            framed = tok.apply_chat_template(messages + [{"role": "user", "content": _CHAT_SENTINEL}],
                                             tokenize=False, add_generation_prompt=True)
            head, tail = framed.split(_CHAT_SENTINEL)
            prefix_ids = tok(head, add_special_tokens=False)["input_ids"]
            rows = [tok(p + tail, add_special_tokens=False)["input_ids"] for p in prompts]
            request_only = [tok(p, add_special_tokens=False)["input_ids"] for p in prompts]
        elif prefix:
            prefix_ids = tok(prefix, add_special_tokens=True)["input_ids"]
            rows = [tok(p, add_special_tokens=False)["input_ids"] for p in prompts]
            request_only = rows
        else:
            prefix_ids = []
            rows = [tok(p, add_special_tokens=True)["input_ids"] for p in prompts]
            request_only = rows
        return list(prefix_ids), [list(r) for r in rows], [list(r) for r in request_only]

    def _encode_folded(self, prompts: Sequence[str], prefixes: Sequence[str | None]
                       ) -> tuple[list[int], list[list[int]], list[list[int]]]:
        """:meth:`_encode` of raw rows that each have their own prefix: each row is its
        prefix's ids then its own, as the shared-prefix path sees them, with no shared
        prefix (the fleet's batches merge requests whose prefixes differ)."""
        tok = self.lm.tokenizer
        rows: list[list[int]] = []
        request_only: list[list[int]] = []
        for i, (p, prefix) in enumerate(zip(prompts, prefixes)):
            if not p or not p.strip():
                raise LlmError("empty_prompt", f"prompt {i} is empty")
            if prefix:
                own = list(tok(p, add_special_tokens=False)["input_ids"])
                rows.append(list(tok(prefix, add_special_tokens=True)["input_ids"]) + own)
            else:
                own = list(tok(p, add_special_tokens=True)["input_ids"])
                rows.append(own)
            request_only.append(own)
        return [], rows, request_only

    # ------------------------------------------------------------------ forward helpers
    def _forward(self, ids: torch.Tensor, mask: torch.Tensor, positions: torch.Tensor,
                 cache, plan: SteeringPlan, logits_last_only: bool = True,
                 same_below: Sequence[Hashable] | None = None):
        """One forward pass of the float32 model under ``plan``.

        ``same_below``: per row, a key that is equal for rows whose ids, mask, positions
        and past are the same. Below the first steered block such rows have the same
        states whatever their steering, so those blocks run once per distinct key (a
        curve's orders at every alpha) and the rows part at the first steered block
        (``share_rows``)."""
        if self.stopping.is_set():
            raise LlmError("stopping", "llm_steer is stopping")
        self.forward_passes += 1
        split = (_SharedBelow.of(same_below, plan, cache)
                 if same_below is not None and self.settings.share_rows else None)
        if split is not None:
            ids, mask, positions = (t.index_select(0, split.rows) for t in (ids, mask, positions))
            split.narrow(cache)
        kwargs = {self._cache_kw: cache}
        with plan.applied(self.lm.layers), (split.applied(self.lm.layers) if split
                                            else contextlib.nullcontext()):
            out = self.lm.model(input_ids=ids, attention_mask=mask, position_ids=positions,
                                use_cache=True, logits_to_keep=1 if logits_last_only else 0,
                                **kwargs)
        new_cache = getattr(out, self._cache_kw, None)
        if new_cache is None:
            new_cache = getattr(out, "past_key_values", None)
        if split is not None:
            split.widen(new_cache)
        return out.logits, new_cache

    def _prefix_state(self, prefix_ids: list[int], row_keys: list[tuple], plan: SteeringPlan,
                      use_cache: bool):
        """KV cache for the shared prefix, for all rows (None when there is no prefix)."""
        if not prefix_ids:
            return None, 0
        n = len(row_keys)
        uniform = all(k == row_keys[0] for k in row_keys)
        key = ((tuple(prefix_ids), ONE_STEERING, row_keys[0]) if uniform
               else (tuple(prefix_ids), ROWS_STEERED_APART, tuple(row_keys)))
        cache = self.prefix_cache.get(key) if use_cache else None
        if cache is None:
            # One prefix row per distinct steering: rows that share one (a decision's
            # orders, a curve's orders at each alpha) share its keys and values.
            firsts, spread = _distinct_rows(row_keys)
            ids = torch.tensor([prefix_ids] * len(firsts))
            mask = torch.ones_like(ids)
            pos = torch.arange(len(prefix_ids)).unsqueeze(0).expand(len(firsts), -1)
            _, cache = self._forward(ids, mask, pos, None, plan.select(firsts),
                                     same_below=[0] * len(firsts))   # one prefix text
            if not uniform:
                cache.batch_select_indices(torch.tensor(spread))
            if use_cache:
                self.prefix_cache.put(key, cache)
            cached = 0
        else:
            cached = len(prefix_ids)
        if uniform and n > 1:
            cache.batch_repeat_interleave(n)
        return cache, cached

    def _conditions(self, rows: Sequence[Steering | None], request_ids: list[list[int]]) -> list[bool]:
        """Per row: does its condition hold (True when it has none)? Read unsteered."""
        gates = [True] * len(rows)
        for i, steering in enumerate(rows):
            cond = steering.condition if steering is not None else None
            if cond is None:
                continue
            layer = cond.layer if cond.layer is not None else min(steering.layers or self.layers)
            mean_h = self._mean_hidden(request_ids[i], layer)
            v = self.vectors[cond.concept].directions[layer]
            cos = float(torch.nn.functional.cosine_similarity(mean_h, v, dim=0))
            gates[i] = cos > cond.threshold if cond.direction == "above" else cos < cond.threshold
        return gates

    def _mean_hidden(self, ids: list[int], layer: int) -> torch.Tensor:
        # A one-token "input" then the rest as "continuation" makes mean_continuation the
        # mean over every token but the first (the attention sink).
        if len(ids) < 2:
            text = PieceIds(tuple(ids), ())
            return extract_hidden(self.lm, [text], position="last", layers=[layer])[0, 0]
        text = PieceIds(tuple(ids[:1]), tuple(ids[1:]))
        return extract_hidden(self.lm, [text], position="mean_continuation", layers=[layer])[0, 0]

    # ------------------------------------------------------------------ generation
    def generate(self, prompts: Sequence[str], steering: Steering | Sequence[Steering] | None = None,
                 **kw) -> list[Generation]:
        """Steered generation for a batch of prompts (see schemas.llm.GenerateRequest;
        the keywords are :meth:`_generate`'s).

        A greedy request that comes while the same request is being computed or waits its
        turn takes that one's answer (``shared``): two robots that meet the same new
        object ask for the same composer and value-map code at about the same time, and
        the second waited for the model to write it again. A request that comes after the
        first one's answer is computed anew (the planner keeps the answers it got)."""
        key = None if compute_thread.on_it() else _generation_key(prompts, steering, kw)
        if key is None:
            return self._generate(prompts, steering, **kw)
        with self._in_flight_lock:
            flight = self._in_flight.get(key)
            leader = flight is None
            if flight is None:
                flight = self._in_flight[key] = Future()
        if not leader:
            return [g.model_copy(update={"shared": True}) for g in flight.result()]
        try:
            out = self._generate(prompts, steering, **kw)
            flight.set_result([g.model_copy() for g in out])
            return out
        except BaseException as e:
            flight.set_exception(e)
            raise
        finally:
            with self._in_flight_lock:
                del self._in_flight[key]

    @computes
    def _generate(self, prompts: Sequence[str], steering: Steering | Sequence[Steering] | None = None,
                  *, max_new_tokens: int = 64, temperature: float = 0.0, top_p: float = 1.0,
                  top_k: int = 0, seed: int | None = None, stop: Sequence[str] = (),
                  chat: bool = False, system: str | None = None,
                  history: Sequence[ChatMessage] = (), prefix: str | None = None,
                  options: Sequence[str] | None = None,
                  logits_processors: Sequence[LogitsProcessor] = (),
                  use_prefix_cache: bool = True,
                  stop_from_prompt: bool = False) -> list[Generation]:
        prompts = list(prompts)
        if not prompts:
            raise LlmError("empty_prompt", "no prompts given")
        if len(prompts) > self.settings.max_batch:
            raise LlmError("batch_too_large", f"{len(prompts)} rows; at most {self.settings.max_batch}")
        if max_new_tokens < 1 or max_new_tokens > self.settings.max_new_tokens_limit:
            raise LlmError("bad_request", f"max_new_tokens must be in 1..{self.settings.max_new_tokens_limit}")
        rows_steering = self._row_steering(steering, len(prompts))
        if options is not None and (not options or any(not o for o in options)):
            raise LlmError("bad_request", "options must be non-empty strings")
        with self.lock:
            return self._generate_locked(GenerationJob(
                prompts=prompts, rows_steering=rows_steering, max_new_tokens=max_new_tokens,
                temperature=temperature, top_p=top_p, top_k=top_k, seed=seed, stop=list(stop),
                chat=chat, system=system, history=list(history), prefix=prefix, options=options,
                processors=list(logits_processors), use_prefix_cache=use_prefix_cache,
                stop_from_prompt=stop_from_prompt))

    def _row_steering(self, steering, n: int) -> list[Steering | None]:
        if steering is None or isinstance(steering, Steering):
            rows = [steering] * n
        else:
            rows = list(steering)
            if len(rows) != n:
                raise LlmError("bad_request", f"{len(rows)} steering rows for {n} prompts")
        for s in rows:
            self.check_steering(s)
        return rows

    def _prepare(self, prompts, rows_steering, chat, system, history, prefix, use_prefix_cache,
                 new_tokens: int, row_prefixes: Sequence[str | None] | None = None):
        if row_prefixes is not None:
            prefix_ids, row_ids, request_ids = self._encode_folded(prompts, row_prefixes)
        else:
            prefix_ids, row_ids, request_ids = self._encode(prompts, chat, system, history,
                                                            prefix)
        limit = self._token_limit(new_tokens)
        for i, ids in enumerate(row_ids):
            if len(prefix_ids) + len(ids) > limit:
                raise LlmError("prompt_too_long",
                               f"prompt {i} is {len(prefix_ids) + len(ids)} tokens; the limit is "
                               f"{limit} (max_prompt_tokens {self.settings.max_prompt_tokens}, "
                               f"context {self.lm.max_positions}, minus {new_tokens} new tokens)")
        gates = self._conditions(rows_steering, request_ids)
        effective = [s if g else None for s, g in zip(rows_steering, gates)]
        plan = SteeringPlan.build(effective, self.vectors, self.scales, self.layers,
                                  self.lm.hidden_size, self.lm.dtype)
        keys = [steering_key(s, self.layers, self.vectors) for s in effective]
        cache, cached = self._prefix_state(prefix_ids, keys, plan, use_prefix_cache)
        steered = [bool(k) for k in keys]
        return prefix_ids, row_ids, plan, cache, cached, steered

    def _steps(self, cache, mask: torch.Tensor, plan: SteeringPlan, new_tokens: int,
               kv: FastKV | None = None):
        """The decode-step runner for one request: fast when available, else float32.
        ``kv``: the fast decoder's own state after it ran the prompt (fast prefill)."""
        if self.fast is not None and kv is not None:
            return _FastSteps(self, self.fast, None, mask, plan, new_tokens, kv=kv)
        if self.fast is not None and cache is not None:
            try:
                return _FastSteps(self, self.fast, cache, mask, plan, new_tokens)
            except (AttributeError, ValueError) as e:    # a cache type it cannot copy
                log.warning("fast decoding unavailable for this request: %s", e)
        return _FloatSteps(self, cache, mask, plan)

    def _prefill(self, prefix_ids, row_ids, plan, cache, share_rows: bool = False):
        """Forward each row's ids after the prefix, left-padded; returns last logits etc.
        ``share_rows``: rows with the same ids run once below the first steered block."""
        ids, mask, positions, full_ids = self._padded_rows(prefix_ids, row_ids)
        same_below = [tuple(r) for r in row_ids] if share_rows else None
        logits, cache = self._forward(ids, mask, positions, cache, plan, same_below=same_below)
        next_pos = positions[:, -1] + 1
        return logits[:, -1].float(), cache, mask, next_pos, full_ids

    def _padded_rows(self, prefix_ids, row_ids):
        """Each row's ids after the prefix, left-padded: (ids [n, width], attention mask
        [n, prefix + width], positions [n, width], prefix + ids [n, prefix + width])."""
        pad = self.lm.tokenizer.pad_token_id
        n = len(row_ids)
        width = max(len(r) for r in row_ids)
        p = len(prefix_ids)
        ids = torch.full((n, width), pad, dtype=torch.long)
        suffix_mask = torch.zeros((n, width), dtype=torch.long)
        for i, r in enumerate(row_ids):
            ids[i, width - len(r):] = torch.tensor(r)
            suffix_mask[i, width - len(r):] = 1
        mask = torch.cat([torch.ones((n, p), dtype=torch.long), suffix_mask], dim=1)
        # Positions count real tokens only, so a left-padded row sees the same positions as
        # it would alone (pads get a dummy position; they are masked anyway).
        positions = (mask.cumsum(-1) - 1).clamp(min=0)[:, p:]
        full_ids = torch.cat([torch.tensor([prefix_ids] * n, dtype=torch.long).reshape(n, p), ids], 1)
        return ids, mask, positions, full_ids

    def _fast_prefill(self, prefix_ids, row_ids, plan, cache, new_tokens: int):
        """:meth:`_prefill` on the fast decoder (generate only), or None where it does
        not serve: no bfloat16 passes (the int4 kernel is slower than float32 on a
        prompt), or a prefix cache it cannot copy. Returns (last logits, steps, next
        positions, full ids): the steps continue from the KV state the prompt left."""
        fast = self.fast
        if fast is None or not self.settings.fast_prefill or fast.bf16_tokens <= 0:
            return None
        if self.stopping.is_set():
            raise LlmError("stopping", "llm_steer is stopping")
        ids, mask, positions, full_ids = self._padded_rows(prefix_ids, row_ids)
        n, p = ids.shape[0], len(prefix_ids)
        capacity = mask.shape[1] + new_tokens + 1
        try:
            kv = fast.new_kv(n, capacity) if cache is None else \
                fast.kv_from_cache(cache, mask[:, :p], capacity)
        except (AttributeError, ValueError) as e:    # a cache type it cannot copy
            log.warning("fast prefill unavailable for this request: %s", e)
            return None
        steps = self._steps(None, mask, plan, new_tokens, kv=kv)
        logits = fast.forward(ids, positions, kv, steps.offsets, last_only=True,
                              valid=mask[:, p:])
        return logits[:, -1], steps, positions[:, -1] + 1, full_ids

    def _generate_locked(self, job: GenerationJob) -> list[Generation]:
        # the decoding below reads the job's fields by these names
        prompts, rows_steering, max_new_tokens = job.prompts, job.rows_steering, job.max_new_tokens
        temperature, top_p, top_k, seed = job.temperature, job.top_p, job.top_k, job.seed
        if temperature < GREEDY_BELOW_TEMPERATURE:
            temperature = 0.0
        stop, options, processors = job.stop, job.options, job.processors
        chat, system, history, prefix = job.chat, job.system, job.history, job.prefix
        use_prefix_cache = job.use_prefix_cache
        tok = self.lm.tokenizer
        prefix_ids, row_ids, plan, cache, cached, steered = self._prepare(
            prompts, rows_steering, chat, system, history, prefix, use_prefix_cache, max_new_tokens)
        n = len(prompts)
        lookup = (n == 1 and temperature <= 0 and options is None and not processors
                  and self.settings.lookup_tokens > 0)
        capacity = max_new_tokens + (self.settings.lookup_tokens if lookup else 0)
        fast_prompt = self._fast_prefill(prefix_ids, row_ids, plan, cache, capacity)
        if fast_prompt is not None:
            logits, steps, next_pos, all_ids = fast_prompt
        else:
            logits, cache, mask, next_pos, all_ids = self._prefill(prefix_ids, row_ids, plan,
                                                                    cache)
            steps = self._steps(cache, mask, plan, capacity)
        generator = None
        if temperature > 0:
            generator = torch.Generator().manual_seed(seed if seed is not None
                                                      else int(torch.randint(0, 2**62, (1,))))
        option_ids = [tuple(tok(o, add_special_tokens=False)["input_ids"]) for o in options] \
            if options is not None else None
        generated: list[list[int]] = [[] for _ in range(n)]
        finish: list[str | None] = [None] * n
        texts = [""] * n
        eos = self._eos_ids
        pad = tok.pad_token_id
        # the prompt's last characters, where a stop sequence may begin (stop_from_prompt)
        reach = max((len(s) for s in stop), default=1) - 1
        leads = [tok.decode(all_ids[i, -8:].tolist(), skip_special_tokens=True)[-reach:]
                 if job.stop_from_prompt and reach > 0 else "" for i in range(n)]
        if lookup:
            # Greedy, one row, nothing rewriting the scores: verifying a draft gives the
            # same tokens as one step at a time (see _decode_with_lookup).
            generated[0], finish[0], texts[0] = self._decode_with_lookup(
                logits, steps, next_pos, all_ids[0].tolist(), max_new_tokens, stop, leads[0],
                self._reference(job), len(prefix_ids))
            max_new_tokens = 0
        for step in range(max_new_tokens):
            scores = logits
            for proc in processors:
                scores = proc(all_ids, scores)
            if option_ids is not None:
                scores = self._constrain_to_options(scores, generated, option_ids)
            next_tokens = self._pick(scores, temperature, top_p, top_k, generator)
            for i in range(n):
                if finish[i] is not None:
                    next_tokens[i] = pad
                    continue
                t = int(next_tokens[i])
                if t in eos:
                    finish[i] = "eos"
                    continue
                generated[i].append(t)
                if option_ids is not None and tuple(generated[i]) in option_ids and not any(
                        len(o) > len(generated[i]) and o[:len(generated[i])] == tuple(generated[i])
                        for o in option_ids):
                    finish[i] = "option"
                if stop and (stopped := _stopped_text(tok, generated[i], stop, leads[i])) is not None:
                    texts[i] = stopped
                    finish[i] = "stop"
            if all(f is not None for f in finish) or step == max_new_tokens - 1:
                break
            step_ids = next_tokens.view(n, 1)
            all_ids = torch.cat([all_ids, step_ids], 1)
            logits = steps.step(step_ids, next_pos.view(n, 1))[:, -1]
            next_pos = next_pos + 1
        out = []
        for i in range(n):
            if finish[i] != "stop":
                texts[i] = tok.decode(generated[i], skip_special_tokens=True)
            out.append(Generation(text=texts[i], finish_reason=finish[i] or "length",
                                  prompt_tokens=len(prefix_ids) + len(row_ids[i]),
                                  new_tokens=len(generated[i]), cached_tokens=cached,
                                  steered=steered[i]))
        return out

    def _reference(self, job: GenerationJob) -> Reference | None:
        """The renamed copy of a raw prompt's few-shot part that lookup drafts from too
        (``lookup_rename``; services/llm_steer/drafts.py), or None. The few-shot part is
        the cached ``prefix`` and the request the prompt; without a prefix, the prompt's
        last line is the request."""
        if not self.settings.lookup_rename or job.chat:
            return None
        if job.prefix:
            examples, request = job.prefix, job.prompts[0]
        else:
            examples, _, request = job.prompts[0].rstrip("\n").rpartition("\n")
        tok = self.lm.tokenizer
        return renamed_reference(examples, request,
                                 lambda text: tok(text, add_special_tokens=False)["input_ids"])

    def _decode_with_lookup(self, logits, steps, next_pos, context: list[int],
                            max_new_tokens: int, stop: list[str], lead: str = "",
                            reference: Reference | None = None, split: int = 0
                            ) -> tuple[list[int], str, str]:
        """Greedy decoding of one row with prompt-lookup drafts (exact, not sampled).

        After each chosen token, the longest recent n-gram of the context (prompt and
        output) that occurred earlier proposes the tokens that followed it there. One
        forward pass over [chosen, draft...] yields the model's own greedy pick after each
        of them; the draft is kept up to its first disagreement, plus the model's token
        there, and the KV cache is cropped back to what was kept. Every kept token is the
        argmax given the tokens before it, as in one-at-a-time decoding; only the number
        of forward passes changes. ``reference``: a renamed copy of the prompt's few-shot
        part (before ``split``) that drafts too (services/llm_steer/drafts.py). Returns
        (token ids, finish reason, text cut at the stop sequence; "" unless the reason is
        "stop": the caller decodes the rest).
        """
        tok = self.lm.tokenizer
        eos = self._eos_ids
        k_max, n_max = self.settings.lookup_tokens, self.settings.lookup_ngram
        by_match = self.draft_by_match
        generated: list[int] = []
        pos = int(next_pos.view(-1)[0])
        next_logits = logits[0]

        def accept(t: int) -> tuple[str | None, str]:
            """Append one token; the finish reason (or None) and the stopped text."""
            if t in eos:
                return "eos", ""
            generated.append(t)
            context.append(t)
            if stop and (stopped := _stopped_text(tok, generated, stop, lead)) is not None:
                return "stop", stopped
            if len(generated) >= max_new_tokens:
                return "length", ""
            return None, ""

        while True:
            chosen = int(torch.argmax(next_logits))
            reason, text = accept(chosen)
            if reason is not None:
                break
            budget = max_new_tokens - len(generated)
            draft = _lookup_draft(context, n_max, min(k_max, budget), by_match,
                                  reference, split, budget)
            step = torch.tensor([[chosen] + draft], dtype=torch.long)
            positions = torch.arange(pos, pos + step.shape[1]).unsqueeze(0)
            out = steps.step(step, positions, last_only=not draft, picks_only=True)[0]
            picks = torch.argmax(out, dim=-1).tolist()
            kept = 0
            for d, p in zip(draft, picks):
                if d != p:
                    break
                reason, text = accept(d)
                kept += 1
                if reason is not None:
                    break
            if reason is not None:
                break
            pos += 1 + kept
            next_logits = out[kept] if draft else out[-1]
            if draft and kept < len(draft):
                steps.crop(len(draft) - kept)      # drop the rejected draft's keys and values
        return generated, reason, text

    def _constrain_to_options(self, scores, generated, option_ids):
        masked = torch.full_like(scores, -math.inf)
        eos = next(iter(self._eos_ids)) if self._eos_ids else None
        for i, g in enumerate(generated):
            g = tuple(g)
            allowed = {o[len(g)] for o in option_ids if len(o) > len(g) and o[:len(g)] == g}
            if g in option_ids and eos is not None:
                allowed.add(eos)      # a complete option that another option extends
            if not allowed:           # row already finished; anything (it is discarded)
                masked[i] = scores[i]
                continue
            idx = torch.tensor(sorted(allowed))
            masked[i, idx] = scores[i, idx]
        return masked

    @staticmethod
    def _pick(scores: torch.Tensor, temperature: float, top_p: float, top_k: int,
              generator: torch.Generator | None) -> torch.Tensor:
        if temperature <= 0:   # the caller has made vanishing temperatures 0
            return scores.argmax(-1)
        scores = scores / temperature
        if top_k > 0:
            kth = torch.topk(scores, min(top_k, scores.shape[-1]), dim=-1).values[:, -1:]
            scores = scores.masked_fill(scores < kth, -math.inf)
        probs = torch.softmax(scores, -1)
        if top_p < 1.0:
            sorted_p, order = probs.sort(-1, descending=True)
            keep = sorted_p.cumsum(-1) - sorted_p < top_p     # always keeps the top token
            sorted_p = sorted_p * keep
            probs = torch.zeros_like(probs).scatter(-1, order, sorted_p)
            probs = probs / probs.sum(-1, keepdim=True)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    # ------------------------------------------------------------------ scoring
    @computes
    def next_token_logits(self, prompts: Sequence[str], steering=None, *, chat: bool = False,
                          system: str | None = None, prefix: str | None = None,
                          use_prefix_cache: bool = False) -> torch.Tensor:
        """Logits [B, V] of the next token after each prompt (tests, probes)."""
        rows = self._row_steering(steering, len(prompts))
        with self.lock:
            prefix_ids, row_ids, plan, cache, _, _ = self._prepare(
                list(prompts), rows, chat, system, [], prefix, use_prefix_cache, 0)
            logits, *_ = self._prefill(prefix_ids, row_ids, plan, cache)
        return logits

    def choose(self, prompt: str, options: Sequence[str], steering: Steering | None = None, *,
               chat: bool = False, system: str | None = None, history: Sequence[ChatMessage] = (),
               prefix: str | None = None, use_prefix_cache: bool = True) -> ChoiceResult:
        """Probability of each option as the answer (length-normalised likelihood)."""
        return self.choose_batch([(prompt, options, steering)], chat=chat, system=system,
                                 history=history, prefix=prefix,
                                 use_prefix_cache=use_prefix_cache)[0]

    @computes
    def choose_batch(self, rows: Sequence[tuple[str, Sequence[str], Steering | None]], *,
                     chat: bool = False, system: str | None = None,
                     history: Sequence[ChatMessage] = (), prefix: str | None = None,
                     use_prefix_cache: bool = True,
                     row_prefixes: Sequence[str | None] | None = None) -> list[ChoiceResult]:
        """:meth:`choose` for many (prompt, options, steering) rows in two forward passes.

        All rows share the frame (chat/system/history/prefix) and have the same number of
        options; each row has its own prompt, options and steering. The result of a row is
        the same as :meth:`choose` of that row alone (left padding, positions counted over
        real tokens), which is what lets a decision average over option orders, or a
        calibrator scan alphas, for about the price of one call.

        ``row_prefixes`` (raw prompts only, instead of ``prefix``): each row's own prefix,
        folded into the row (no shared prefix KV), so requests with different prefixes
        share a batch (llm_steer's fleet batching).
        """
        if not rows:
            raise LlmError("bad_request", "choose needs at least one row")
        if len(rows) > self.settings.max_batch * 4:
            raise LlmError("batch_too_large",
                           f"{len(rows)} rows; at most {self.settings.max_batch * 4}")
        option_lists = [list(options) for _, options, _ in rows]
        for options in option_lists:
            if not options:
                raise LlmError("bad_request", "choose needs at least one option")
            if any(not o for o in options):
                raise LlmError("bad_request", "options must be non-empty strings")
            if len(set(options)) != len(options):
                raise LlmError("bad_request", "options must be distinct")
        k = len(option_lists[0])
        if any(len(options) != k for options in option_lists):
            raise LlmError("bad_request", "every row of a batch needs the same number of options")
        steerings = [steering for _, _, steering in rows]
        for s in steerings:
            self.check_steering(s)
        if row_prefixes is not None and (chat or prefix is not None
                                         or len(row_prefixes) != len(rows)):
            raise LlmError("bad_request", "row_prefixes: one per row, raw prompts only "
                                              "(no chat, no shared prefix)")
        # a row folded with its own prefix (the fleet's batches) is the row with that
        # prefix shared: one entry
        frame = (chat, system, tuple(m.model_dump_json() for m in history))
        with self.lock:
            keys = [(frame, row_prefixes[r] if row_prefixes is not None else prefix, prompt,
                     tuple(option_lists[r]),
                     steering.model_dump_json() if steering is not None else "",
                     steering_key(steering, self.layers, self.vectors))
                    for r, (prompt, _, steering) in enumerate(rows)]
            known = self.choice_cache.get_many(keys)
            todo = [r for r, result in enumerate(known) if result is None]
            if todo:
                fresh = self._choose_rows(
                    [rows[r] for r in todo], [option_lists[r] for r in todo], chat, system,
                    history, prefix, use_prefix_cache,
                    [row_prefixes[r] for r in todo] if row_prefixes is not None else None)
                for r, result in zip(todo, fresh):
                    known[r] = result
                self.choice_cache.put_many([(keys[r], result)
                                            for r, result in zip(todo, fresh)])
        # copies: a caller may change what it gets, never what the cache holds
        return [ChoiceResult(dict(r.options), list(r.scores), r.steered)
                for r in known if r is not None]

    def _choose_rows(self, rows, option_lists, chat, system, history, prefix,
                     use_prefix_cache, row_prefixes) -> list[ChoiceResult]:
        """:meth:`choose_batch`'s computation, for the rows the choice cache lacks."""
        steerings = [steering for _, _, steering in rows]
        tok = self.lm.tokenizer
        opt_ids = [[tok(o, add_special_tokens=False)["input_ids"] for o in options]
                   for options in option_lists]
        n = len(rows)
        with self.lock:
            longest = max(len(o) for ids_ in opt_ids for o in ids_)
            prefix_ids, row_ids, plan, cache, _, steered = self._prepare(
                [prompt for prompt, _, _ in rows], steerings, chat, system, list(history),
                prefix, use_prefix_cache, longest, row_prefixes)
            last_logits, cache, mask, next_pos, _ = self._prefill(prefix_ids, row_ids, plan, cache,
                                                                  share_rows=True)
            first_lp = torch.log_softmax(last_logits, -1)          # [n, V]
            # Token t of an option is read from the logits after its tokens before t, so a
            # second pass feeds only the options of two or more tokens, without their last.
            multi = [(r, j) for r in range(n) for j, o in enumerate(opt_ids[r]) if len(o) > 1]
            lp = None
            if multi:
                width = longest - 1
                pad = tok.pad_token_id
                ids = torch.full((len(multi), width), pad, dtype=torch.long)
                omask = torch.zeros((len(multi), width), dtype=torch.long)
                for m, (r, j) in enumerate(multi):
                    o = opt_ids[r][j][:-1]
                    ids[m, :len(o)] = torch.tensor(o)
                    omask[m, :len(o)] = 1
                of_row = torch.tensor([r for r, _ in multi])
                cache.batch_select_indices(of_row)
                full_mask = torch.cat([mask.index_select(0, of_row), omask], 1)
                positions = (next_pos.index_select(0, of_row).view(-1, 1)
                             + torch.arange(width).view(1, -1))
                logits, _ = self._forward(ids, full_mask, positions, cache,
                                          plan.select(of_row), logits_last_only=False,
                                          same_below=[(tuple(row_ids[r]), tuple(opt_ids[r][j][:-1]))
                                                      for r, j in multi])
                lp = torch.log_softmax(logits.float(), -1)
            row_of = {rj: m for m, rj in enumerate(multi)}
        results = []
        for r in range(n):
            totals = []
            for j, o in enumerate(opt_ids[r]):
                total = float(first_lp[r, o[0]])
                for t in range(1, len(o)):
                    total += float(lp[row_of[(r, j)], t - 1, o[t]])
                totals.append(total)
            means = torch.tensor([t / len(o) for t, o in zip(totals, opt_ids[r])],
                                 dtype=torch.float64)
            probs = torch.softmax(means, 0).tolist()
            scores = [OptionScore(option=o, probability=p, logprob_sum=t, mean_logprob=float(m),
                                  tokens=len(ids_))
                      for o, p, t, m, ids_ in zip(option_lists[r], probs, totals,
                                                  means.tolist(), opt_ids[r])]
            results.append(ChoiceResult({s.option: s.probability for s in scores}, scores,
                                        steered[r]))
        return results

    @computes
    def loglik(self, query: str, continuation: str, steering: Steering | None = None) -> float:
        """log p(continuation | query) under a steering setting (the calibrator's check)."""
        result = self.choose(query, [joiner(query, continuation)], steering, use_prefix_cache=False)
        return result.scores[0].logprob_sum

    # ------------------------------------------------------------------ projections
    @computes
    def project(self, items: Sequence[ProjectItem], concepts: Sequence[str],
                token_position: str | None = None, layers: Sequence[int] | None = None
                ) -> list[ProjectedItem]:
        """Per-layer h_l . v_l/|v_l| (first and second component) for each item and concept."""
        # one set of vectors for the whole call: a reload meanwhile must not store one
        # vector's projection under another's id
        known_vectors = dict(self.vectors)
        unknown = [c for c in concepts if c not in known_vectors]
        if unknown:
            raise LlmError("unknown_concept", f"no steering vector for {unknown}; known: {sorted(known_vectors)}")
        vectors = {c: known_vectors[c] for c in concepts}
        if token_position is not None and token_position not in TOKEN_POSITIONS:
            raise LlmError("bad_request", f"token_position must be one of {TOKEN_POSITIONS}")
        layer_list = list(range(self.lm.num_layers)) if layers is None else sorted(set(layers))
        if any(not 0 <= layer < self.lm.num_layers for layer in layer_list):
            raise LlmError("bad_layer", f"layers must be in 0..{self.lm.num_layers - 1}")
        tok = self.lm.tokenizer
        texts = []
        for i, item in enumerate(items):
            if not item.query.strip():
                raise LlmError("empty_prompt", f"item {i} has an empty query")
            t = tokenize_pair(tok, item.query, item.continuation)
            if len(t.ids) > self._token_limit():
                raise LlmError("prompt_too_long", f"item {i} is {len(t.ids)} tokens; limit {self._token_limit()}")
            texts.append(t)
        positions = {c: token_position or vectors[c].meta.get("token_position", "last")
                     for c in concepts}
        if any(p == "mean_continuation" for p in positions.values()) and any(
                not t.continuation_ids for t in texts):
            raise LlmError("bad_request", "mean_continuation needs a continuation in every item")
        store = self.projection_store
        keys = [[(item.query, item.continuation, c, vectors[c].vector_id, positions[c],
                  layer_list) for c in concepts] for item in items]
        known: list[list[ConceptProjection | None]] = [[None] * len(concepts) for _ in items]
        if store is not None:
            flat = store.get_many([k for row in keys for k in row])
            for i in range(len(items)):
                for j in range(len(concepts)):
                    known[i][j] = _projection_from_json(flat[i * len(concepts) + j])
            with self.lock:
                self.projections_from_store += sum(p is not None for row in known for p in row)
        # only the texts with a projection to compute go through the model
        todo = [i for i, row in enumerate(known) if any(p is None for p in row)]
        if todo:
            with self.lock:  # one forward pass per batch, whatever the concepts' positions
                hidden_by_pos = extract_hidden_at(
                    self.lm, [texts[i] for i in todo], sorted(set(positions.values())),
                    batch_size=self.settings.extraction_batch_size, layers=layer_list,
                    by_length=True)
            idx = torch.tensor(layer_list)
            fresh = []
            for k, i in enumerate(todo):
                for j, c in enumerate(concepts):
                    if known[i][j] is not None:
                        continue
                    v = vectors[c]
                    h = hidden_by_pos[positions[c]][k]           # [len(layers), H]
                    first = (h * v.directions[idx]).sum(-1)
                    second = (h * v.second[idx]).sum(-1)
                    made = ConceptProjection(
                        concept=c, vector_id=v.vector_id, token_position=positions[c],
                        layers=[LayerProjection(layer=layer, first=float(a), second=float(b))
                                for layer, a, b in zip(layer_list, first, second)])
                    known[i][j] = made
                    fresh.append((keys[i][j], made.model_dump()))
            with self.lock:
                self.projections_computed += len(fresh)
            if store is not None:
                store.put_many(fresh)
        return [ProjectedItem(projections=[p for p in row if p is not None]) for row in known]

    def vector_ids(self, steering: Steering | Sequence[Steering] | None) -> dict[str, str]:
        rows = [steering] if steering is None or isinstance(steering, Steering) else list(steering)
        out = {}
        for s in rows:
            if s is None:
                continue
            for c in set(s.alpha) | set(s.layer_alpha):
                if c in self.vectors:
                    out[c] = self.vectors[c].vector_id
        return out

