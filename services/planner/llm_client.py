"""How the planner reaches a language model: llm_steer over the bus, or a stand-in.

The planner needs two primitives, both from :mod:`schemas.llm`:

- ``generate(GenerateRequest) -> GenerateReply`` — steered text, with stop sequences and
  ``options`` (the output is exactly one of the given strings, via a token trie);
- ``choose(ChooseRequest) -> ChooseReply`` — option probabilities (length-normalised).

:class:`BusLanguageModel` sends them to the llm_steer service. :class:`ScriptedLanguageModel`
answers from a function, for fast tests of everything around the model.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol

from schemas.llm import (
    KEY_CHOOSE,
    KEY_CHOOSE_BATCH,
    KEY_GENERATE,
    KEY_VECTORS,
    ChooseBatchReply,
    ChooseBatchRequest,
    ChooseReply,
    ChooseRequest,
    GenerateReply,
    GenerateRequest,
    Generation,
    OptionScore,
    VectorsReply,
    VectorsRequest,
)
from spine.errors import BusError

#: Seconds to wait for llm_steer to say which model serves (a vectors list; it waits
#: behind a training run, and then the episode goes without its saved programs).
IDENTITY_TIMEOUT = 3.0


class LanguageModel(Protocol):
    def generate(self, request: GenerateRequest) -> GenerateReply: ...

    def identity(self) -> str | None:
        """Which model and decoder answer ``generate`` now ("<model id>|<decoder>"), or
        None when that is not known: the planner's saved programs are keyed on it."""
        ...

    def choose(self, request: ChooseRequest) -> ChooseReply: ...

    def choose_batch(self, request: ChooseBatchRequest) -> ChooseBatchReply: ...


class BusLanguageModel:
    """llm_steer's ``steerposer/llm/{generate,choose}`` through :class:`spine.bus.Bus`."""

    def __init__(self, bus, timeout: float = 120.0, requester: str | None = None,
                 retry_lost: float = 0.0):
        self.bus = bus
        self.timeout = timeout
        #: who asks (llm_steer forms its batches round-robin over requesters)
        self.requester = requester
        #: seconds to send a call again whose route was lost (spine.bus ``retry_lost``):
        #: the same request gives the same answer, so running it twice does no harm
        self.retry_lost = retry_lost

    def generate(self, request: GenerateRequest) -> GenerateReply:
        return self.bus.request(KEY_GENERATE, request, GenerateReply, timeout=self.timeout,
                                retry_lost=self.retry_lost)

    def identity(self) -> str | None:
        try:
            reply = self.bus.request(KEY_VECTORS, VectorsRequest(), VectorsReply,
                                     timeout=min(self.timeout, IDENTITY_TIMEOUT))
        except (BusError, TimeoutError):       # away, busy or refusing: no saved programs
            return None
        return f"{reply.model_id}|{reply.decoder}" if reply.decoder else None

    def choose(self, request: ChooseRequest) -> ChooseReply:
        if self.requester and request.requester is None:
            request = request.model_copy(update={"requester": self.requester})
        return self.bus.request(KEY_CHOOSE, request, ChooseReply, timeout=self.timeout,
                                retry_lost=self.retry_lost)

    def choose_batch(self, request: ChooseBatchRequest) -> ChooseBatchReply:
        if self.requester and request.requester is None:
            request = request.model_copy(update={"requester": self.requester})
        return self.bus.request(KEY_CHOOSE_BATCH, request, ChooseBatchReply,
                                timeout=self.timeout, retry_lost=self.retry_lost)


class ScriptedLanguageModel:
    """A stand-in model: ``complete(prompt_text, request) -> text`` decides every answer.

    ``prompt_text`` is prefix + prompt, as the real model would see it. With ``options``
    the scripted text must be one of them (else the first option is returned, as a
    constrained decoder would never return anything else). ``choose`` scores options by
    ``score(prompt, option, request)`` (default: uniform).
    """

    def __init__(self, complete: Callable[[str, GenerateRequest], str],
                 score: Callable[[str, str, ChooseRequest], float] | None = None):
        self.complete = complete
        self.score = score or (lambda prompt, option, request: 0.0)
        self.requests: list[GenerateRequest | ChooseRequest] = []

    def identity(self) -> str | None:
        return None      # a script may answer differently in every test: never saved

    def generate(self, request: GenerateRequest) -> GenerateReply:
        self.requests.append(request)
        started = time.perf_counter()
        prompt = (request.prefix or "") + (request.prompt or "")
        text = self.complete(prompt, request)
        finish = "eos"
        if request.options is not None:
            if text not in request.options:
                text = request.options[0]
            finish = "option"
        else:
            # as llm_steer does: the earliest stop; with stop_from_prompt one may begin in
            # the prompt's last characters
            reach = max((len(s) for s in request.stop), default=1) - 1
            lead = prompt[len(prompt) - reach:] if request.stop_from_prompt and reach > 0 else ""
            joined = lead + text
            cuts = [i for s in request.stop
                    if (i := joined.find(s, max(0, len(lead) - len(s) + 1))) >= 0]
            if cuts:
                text, finish = joined[len(lead):max(min(cuts), len(lead))], "stop"
        return GenerateReply(
            generations=[Generation(text=text, finish_reason=finish,
                                    prompt_tokens=len(prompt.split()),
                                    new_tokens=max(1, len(text.split())),
                                    steered=not request.steering.is_zero())],
            model_id="scripted", layers=request.steering.layers or [],
            seconds=time.perf_counter() - started)

    def choose(self, request: ChooseRequest) -> ChooseReply:
        self.requests.append(request)
        scores = {o: float(self.score(request.prompt, o, request)) for o in request.options}
        top = max(scores.values())
        weights = {o: math.exp(s - top) for o, s in scores.items()}
        total = sum(weights.values())
        probs = {o: w / total for o, w in weights.items()}
        return ChooseReply(
            options=probs,
            scores=[OptionScore(option=o, probability=p, logprob_sum=scores[o],
                                mean_logprob=scores[o], tokens=1) for o, p in probs.items()],
            model_id="scripted", steered=not request.steering.is_zero(), seconds=0.0)

    def choose_batch(self, request: ChooseBatchRequest) -> ChooseBatchReply:
        results = [self.choose(ChooseRequest(prompt=(request.prefix or "") + row.prompt,
                                             options=row.options, steering=row.steering,
                                             chat=request.chat, system=request.system))
                   for row in request.rows]
        return ChooseBatchReply(results=results, model_id="scripted", seconds=0.0)


class EngineLanguageModel:
    """llm_steer's :class:`~services.llm_steer.engine.SteerEngine` in this process.

    For benchmarks and slow tests that want the real model without a running llm_steer
    service; the requests and replies are the same models as over the bus.
    """

    def __init__(self, engine):
        self.engine = engine

    def identity(self) -> str | None:
        return f"{self.engine.lm.model_id}|{self.engine.decoder_id}"

    def generate(self, request: GenerateRequest) -> GenerateReply:
        started = time.perf_counter()
        generations = self.engine.generate(
            request.rows(), request.row_steering or request.steering,
            max_new_tokens=request.max_new_tokens, temperature=request.temperature,
            top_p=request.top_p, top_k=request.top_k, seed=request.seed, stop=request.stop,
            chat=request.chat, system=request.system, history=request.history,
            prefix=request.prefix, options=request.options,
            use_prefix_cache=request.use_prefix_cache, stop_from_prompt=request.stop_from_prompt)
        return GenerateReply(generations=generations, model_id=str(self.engine.settings.model),
                             layers=list(self.engine.layers), seconds=time.perf_counter() - started,
                             decoder=self.engine.decoder_id)

    def choose(self, request: ChooseRequest) -> ChooseReply:
        started = time.perf_counter()
        result = self.engine.choose(request.prompt, request.options, request.steering,
                                    chat=request.chat, system=request.system,
                                    history=request.history, prefix=request.prefix,
                                    use_prefix_cache=request.use_prefix_cache)
        return ChooseReply(options=result.options, scores=result.scores,
                           model_id=str(self.engine.settings.model), steered=result.steered,
                           seconds=time.perf_counter() - started)

    def choose_batch(self, request: ChooseBatchRequest) -> ChooseBatchReply:
        started = time.perf_counter()
        results = self.engine.choose_batch(
            [(row.prompt, row.options, row.steering) for row in request.rows],
            chat=request.chat, system=request.system, history=request.history,
            prefix=request.prefix, use_prefix_cache=request.use_prefix_cache)
        seconds = time.perf_counter() - started
        model_id = str(self.engine.settings.model)
        return ChooseBatchReply(
            results=[ChooseReply(options=r.options, scores=r.scores, model_id=model_id,
                                 steered=r.steered, seconds=seconds) for r in results],
            model_id=model_id, seconds=seconds)
