"""One generation call as :class:`~services.llm_steer.engine.SteerEngine` runs it: the
rows (prompts and their steering) and how to decode them.

``SteerEngine.generate`` checks a request's limits and builds one; the decoding under
the engine's lock reads it. Frozen: nothing in a call changes what was asked.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from schemas.llm import ChatMessage, Steering


@dataclass(frozen=True)
class GenerationJob:
    prompts: list[str]
    #: one per prompt (None: that row is not steered)
    rows_steering: list[Steering | None]
    max_new_tokens: int
    #: 0: greedy; otherwise sampled with top_p / top_k, from ``seed`` if given
    temperature: float = 0.0
    top_p: float = 1.0
    top_k: int = 0
    seed: int | None = None
    stop: list[str] = field(default_factory=list)
    chat: bool = False
    system: str | None = None
    history: list[ChatMessage] = field(default_factory=list)
    #: text every row continues from (its KV cache is shared, and kept when allowed)
    prefix: str | None = None
    #: the answer must be one of these (constrained decoding), or free text when None
    options: Sequence[str] | None = None
    #: (input ids, scores) -> scores, applied in order at every step
    processors: list[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = field(
        default_factory=list)
    use_prefix_cache: bool = True
    #: a stop sequence may begin in the prompt's last characters (see GenerateRequest)
    stop_from_prompt: bool = False
