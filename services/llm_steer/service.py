"""llm_steer on the bus: ``steerposer/llm/{generate,choose,project,vectors,status}``.

The handlers only translate: request model -> :class:`SteerEngine` call -> reply model.
``choose`` and ``choose_batch`` requests from the fleet (each robot's decision, the
calibrator's curves) go through :class:`~services.llm_steer.batcher.ChooseBatcher`:
those that arrive while the model is busy share one forward pass, taken round-robin per
requester. ``generate`` stays one request at a time, in arrival order: its prompt-lookup
decoding is for one row, and ~6 tokens a pass alone beat 1 token a row batched.
Every bad input becomes a clean error reply (``ServiceError(code, message)``) and the
service keeps serving; the bus answers malformed JSON before a handler runs.
"""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from schemas.events import SteeringVectorTrained
from schemas.llm import (
    KEY_CHOOSE,
    KEY_CHOOSE_BATCH,
    KEY_GENERATE,
    KEY_PROJECT,
    KEY_STATUS,
    KEY_VECTORS,
    ChooseBatchReply,
    ChooseBatchRequest,
    ChooseReply,
    ChooseRequest,
    GenerateReply,
    GenerateRequest,
    LlmStatus,
    LlmStatusRequest,
    ProjectReply,
    ProjectRequest,
    ResultCounts,
    VectorsReply,
    VectorsRequest,
)
from services.llm_steer.batcher import ChooseBatcher
from services.llm_steer.engine import BUILTIN_CONCEPTS, BUILTIN_DATASETS, SteerEngine
from services.llm_steer.errors import LlmError
from services.llm_steer.vectors import (
    DatasetError,
    SteeringVector,
    load_dataset,
    pairs_hash,
    parse_pairs,
    vector_paths,
)
from spine.bus import Bus
from spine.errors import ServiceError

log = logging.getLogger("steerposer.llm_steer.service")
SERVICE = "llm_steer"


#: generate requests taken at once (each waits for the compute thread): enough for a
#: fleet's planners to each have one in, and the CLI beside them
GENERATE_WORKERS = 8


def trained_event(engine: SteerEngine, vector: SteeringVector,
                  source: str = SERVICE) -> SteeringVectorTrained:
    m = vector.meta
    return SteeringVectorTrained(
        source=source, concept=vector.concept, vector_id=vector.vector_id,
        path=str(vector_paths(engine.vectors_dir, vector.concept)[0]), method=m["method"],
        model_id=m["model_id"], num_layers=m["num_layers"], hidden_size=m["hidden_size"],
        token_position=m["token_position"], dataset_hash=m["dataset_hash"], n_pairs=m["n_pairs"],
        explained_variance=m["explained_variance"])


class LlmSteerService:
    def __init__(self, engine: SteerEngine, bus: Bus):
        self.engine = engine
        self.bus = bus
        #: requests being computed; stop() waits for them (see stop)
        self._busy = 0
        self._idle = threading.Condition()
        self._stopping = False
        settings = engine.settings
        self.batcher = ChooseBatcher(engine.choose_batch, max_rows=settings.batch_rows,
                                     wait_seconds=settings.batch_wait_ms / 1000.0)
        self.started = time.monotonic()
        #: requests taken per key (answered or failed), for ``status``
        self.requests: dict[str, int] = {}

    def stop(self, timeout: float = 10.0) -> bool:
        """Refuse new requests, end the ones in progress at their next forward pass, and
        wait for them (at most ``timeout`` s). True when none is left computing.

        A thread still inside torch when the interpreter exits makes it abort with
        ``terminate called without an active exception`` (torch's C++ threads are torn
        down under it): that was the noise at shutdown. ``__main__`` exits without the
        interpreter's teardown if this returns False."""
        with self._idle:
            self._stopping = True
            self.engine.stopping.set()
            self.batcher.close()
            b = self.batcher
            log.info("choose requests: %d in %d batches (largest %d requests); %d forward "
                     "passes", b.requests, b.batches, b.largest, self.engine.forward_passes)
            return self._idle.wait_for(lambda: self._busy == 0, timeout)

    def start(self) -> None:
        # several workers: a request that comes while the same one is being computed
        # takes its answer (SteerEngine.generate); the model still runs one at a time
        self.bus.serve(KEY_GENERATE, GenerateRequest, self._guard(self.generate),
                       workers=GENERATE_WORKERS)
        # several workers: concurrent requests wait together, and share a batch
        workers = self.engine.settings.choose_workers
        self.bus.serve(KEY_CHOOSE, ChooseRequest, self._guard(self.choose), workers=workers)
        self.bus.serve(KEY_CHOOSE_BATCH, ChooseBatchRequest, self._guard(self.choose_batch),
                       workers=workers)
        self.bus.serve(KEY_PROJECT, ProjectRequest, self._guard(self.project))
        self.bus.serve(KEY_VECTORS, VectorsRequest, self._guard(self.vectors))
        self.bus.serve(KEY_STATUS, LlmStatusRequest, self.status)
        self.bus.declare_alive(SERVICE)

    def _guard(self, handler):
        name = handler.__name__
        def run(request):
            with self._idle:
                if self._stopping:
                    raise ServiceError("stopping", "llm_steer is stopping")
                self._busy += 1
                self.requests[name] = self.requests.get(name, 0) + 1
            try:
                return handler(request)
            except LlmError as e:
                raise ServiceError(e.code, e.message) from None
            except DatasetError as e:
                raise ServiceError("bad_dataset", str(e)) from None
            except ValueError as e:      # request-level validation (e.g. prompt vs prompts)
                raise ServiceError("bad_request", str(e)) from None
            finally:
                with self._idle:
                    self._busy -= 1
                    self._idle.notify_all()
        return run

    # ------------------------------------------------------------------ handlers
    def status(self, _req: LlmStatusRequest) -> LlmStatus:
        """Answered beside the model (no compute lock): what serves and what was done."""
        engine, cache = self.engine, self.engine.choice_cache
        with self._idle:
            requests = dict(self.requests)
        return LlmStatus(
            model_id=engine.lm.model_id, decoder=engine.decoder_id,
            vectors={c: v.vector_id for c, v in dict(engine.vectors).items()},
            steering_layers=list(engine.layers), up_seconds=time.monotonic() - self.started,
            requests=requests,
            choice_rows=ResultCounts(memory=cache.hits, store=cache.store_hits,
                                     computed=cache.computed),
            projections=ResultCounts(store=engine.projections_from_store,
                                     computed=engine.projections_computed),
            result_store=str(engine.result_store_dir) if engine.result_store_dir else None,
            forward_passes=engine.forward_passes)

    def generate(self, req: GenerateRequest) -> GenerateReply:
        t0 = time.perf_counter()
        prompts = req.rows()
        steering = req.row_steering if req.row_steering is not None else req.steering
        gens = self.engine.generate(
            prompts, steering, max_new_tokens=req.max_new_tokens, temperature=req.temperature,
            top_p=req.top_p, top_k=req.top_k, seed=req.seed, stop=req.stop, chat=req.chat,
            system=req.system, history=req.history, prefix=req.prefix, options=req.options,
            use_prefix_cache=req.use_prefix_cache, stop_from_prompt=req.stop_from_prompt)
        first = steering if not isinstance(steering, list) else (steering[0] if steering else None)
        layers = (first.layers if first is not None and first.layers else self.engine.layers)
        return GenerateReply(generations=gens, model_id=self.engine.lm.model_id, layers=layers,
                             seconds=time.perf_counter() - t0,
                             vector_ids=self.engine.vector_ids(steering),
                             decoder=self.engine.decoder_id)

    def choose(self, req: ChooseRequest) -> ChooseReply:
        t0 = time.perf_counter()
        res = self.batcher.submit(req.requester, [(req.prompt, req.options, req.steering)],
                                  chat=req.chat, system=req.system, history=req.history,
                                  prefix=req.prefix, use_prefix_cache=req.use_prefix_cache)[0]
        return ChooseReply(options=res.options, scores=res.scores, model_id=self.engine.lm.model_id,
                           steered=res.steered, seconds=time.perf_counter() - t0,
                           vector_ids=self.engine.vector_ids(req.steering))

    def choose_batch(self, req: ChooseBatchRequest) -> ChooseBatchReply:
        t0 = time.perf_counter()
        if len({len(row.options) for row in req.rows}) > 1:
            raise ServiceError("bad_request",
                               "every row of a batch needs the same number of options")
        results = self.batcher.submit(
            req.requester, [(row.prompt, row.options, row.steering) for row in req.rows],
            chat=req.chat, system=req.system, history=req.history, prefix=req.prefix,
            use_prefix_cache=req.use_prefix_cache)
        seconds = time.perf_counter() - t0
        model_id = self.engine.lm.model_id
        return ChooseBatchReply(
            results=[ChooseReply(options=r.options, scores=r.scores, model_id=model_id,
                                 steered=r.steered, seconds=seconds,
                                 vector_ids=self.engine.vector_ids(row.steering))
                     for r, row in zip(results, req.rows)],
            model_id=model_id, seconds=seconds)

    def project(self, req: ProjectRequest) -> ProjectReply:
        t0 = time.perf_counter()
        items = self.engine.project(req.items, req.concepts, req.token_position, req.layers)
        return ProjectReply(items=items, model_id=self.engine.lm.model_id,
                            seconds=time.perf_counter() - t0)

    def vectors(self, req: VectorsRequest) -> VectorsReply:
        trained = None
        if req.action == "train":
            trained = self.train(req)
        elif req.action == "train_builtin":
            if req.concept not in BUILTIN_CONCEPTS:
                raise ServiceError("unknown_concept", f"{req.concept!r} is not a built-in "
                                   f"concept; built-in: {list(BUILTIN_CONCEPTS)}")
            vector = self.engine.train_builtin([req.concept], progress=False)[0]
            self.bus.publish(trained_event(self.engine, vector))
            trained = self.engine.vector_info(vector)
        return VectorsReply(vectors=self.engine.list_vectors(), errors=dict(self.engine.vector_errors),
                            trained=trained, model_id=self.engine.lm.model_id,
                            decoder=self.engine.decoder_id)

    def train(self, req: VectorsRequest):
        if not req.concept:
            raise ServiceError("bad_request", "train needs a concept name")
        if (req.dataset_path is None) == (req.pairs is None):
            raise ServiceError("bad_request", "train needs exactly one of dataset_path or pairs")
        path: str | None
        if req.dataset_path is not None:
            dataset = self._served_dataset(req.dataset_path)
            pairs, digest = load_dataset(dataset)
            path = str(dataset)
        else:
            pairs = parse_pairs([p.model_dump() for p in req.pairs or []], "pairs")
            digest, path = pairs_hash(pairs), req.dataset_name
        vector = self.engine.train(req.concept, pairs, method=req.method,
                                   position=req.token_position, pairing=req.pairing,
                                   dataset_hash=digest, dataset_path=path)
        self.bus.publish(trained_event(self.engine, vector))
        return self.engine.vector_info(vector)

    def dataset_roots(self) -> list[Path]:
        """Folders a ``dataset_path`` over the bus may name: the service's own files."""
        return [(self.engine.common.data_dir / "datasets").resolve(),
                BUILTIN_DATASETS.resolve()]

    def _served_dataset(self, dataset_path: str) -> Path:
        # Resolved (symlinks and '..' followed) before the check. The refusal is the same
        # for every outside path, so a client learns nothing about the files there.
        try:
            path = Path(dataset_path).expanduser().resolve()
        except (OSError, RuntimeError, ValueError):
            path = None
        if path is None or not any(path.is_relative_to(r) for r in self.dataset_roots()):
            raise ServiceError(
                "path_not_allowed",
                "dataset_path must name a file under the service's <data_dir>/datasets/ or "
                "datasets/concepts/; send the pairs inline instead (the CLI does)")
        return path

    def train_missing_builtin(self) -> None:
        """First start: train the project's concept vectors that do not exist yet."""
        missing = self.engine.missing_builtin_concepts()
        if not missing or not self.engine.settings.train_on_start:
            return
        log.info("built-in concept vectors %s missing (first start, or their dataset changed): "
                 "from the vector cache where it has them, else trained", missing)
        for vector in self.engine.train_builtin(missing, progress=True):
            self.bus.publish(trained_event(self.engine, vector))
