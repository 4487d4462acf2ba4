"""Reading hidden states at the output of each decoder block, batched and padding-safe.

Layer convention (the whole project's): layer index L is the output of decoder block L,
i.e. transformers' ``hidden_states[L + 1]``. We read it with a forward hook on block L,
the same module whose output steering modifies (services/llm_steer/steering.py), so
extraction and application cannot drift apart by one.

A text pair is tokenized as two pieces — the input, then the continuation — and the token
ids are concatenated. That makes "which tokens are the continuation" exact (no guessing
from character offsets) and the same for training, projections and scoring.

Batches are right-padded; the attention mask decides which position is a row's last real
token, so a vector never depends on batch size (the classic bug: ``hidden[:, -1]`` under
right padding reads a pad token).
"""
from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tqdm import tqdm

from services.llm_steer.model_loading import LoadedModel

TokenPosition = Literal["last", "mean_continuation"]
TOKEN_POSITIONS: tuple[str, ...] = ("last", "mean_continuation")


@dataclass(frozen=True)
class PieceIds:
    """One text as (input ids, continuation ids); the continuation may be empty."""

    input_ids: tuple[int, ...]
    continuation_ids: tuple[int, ...]

    @property
    def ids(self) -> tuple[int, ...]:
        return self.input_ids + self.continuation_ids


def joiner(input_text: str, continuation: str) -> str:
    """The continuation as it follows the input: with one separating space unless the
    input already ends in whitespace or the continuation starts with it/punctuation."""
    if not continuation or not input_text:
        return continuation
    if input_text[-1].isspace() or continuation[0].isspace() or continuation[0] in ",.;:!?)'\"":
        return continuation
    return " " + continuation


def tokenize_pair(tokenizer, input_text: str, continuation: str = "") -> PieceIds:
    first = tokenizer(input_text, add_special_tokens=True)["input_ids"]
    rest = tokenizer(joiner(input_text, continuation), add_special_tokens=False)["input_ids"] \
        if continuation else []
    return PieceIds(tuple(first), tuple(rest))


def base_model(model: torch.nn.Module) -> torch.nn.Module:
    """The decoder stack without the LM head: extraction needs no vocabulary logits."""
    return getattr(model, "base_model", model)


def extract_hidden(lm: LoadedModel, texts: Sequence[PieceIds], position: str = "last",
                   batch_size: int = 16, layers: Sequence[int] | None = None,
                   progress: bool | str = False) -> torch.Tensor:
    """Hidden states [len(texts), len(layers), hidden] (float32) at ``position``.

    ``last``: the last real token of each text. ``mean_continuation``: the mean over the
    continuation's tokens (every text must have one).
    """
    return extract_hidden_at(lm, texts, (position,), batch_size=batch_size, layers=layers,
                             progress=progress)[position]


@torch.inference_mode()
def extract_hidden_at(lm: LoadedModel, texts: Sequence[PieceIds], positions: Sequence[str],
                      batch_size: int = 16, layers: Sequence[int] | None = None,
                      progress: bool | str = False,
                      by_length: bool = False) -> dict[str, torch.Tensor]:
    """:func:`extract_hidden` at several token positions from one forward pass per batch.

    ``by_length``: batch texts of similar length together (less padding; the rows come
    back in the order given). Padding is masked, so the values do not depend on it.
    """
    positions = tuple(dict.fromkeys(positions))
    bad = [p for p in positions if p not in TOKEN_POSITIONS]
    if bad or not positions:
        raise ValueError(f"token position {bad}: expected one of {TOKEN_POSITIONS}")
    layer_list = list(range(lm.num_layers)) if layers is None else list(layers)
    out = {p: torch.empty(len(texts), len(layer_list), lm.hidden_size, dtype=torch.float32)
           for p in positions}
    if not texts:
        return out
    if "mean_continuation" in positions and any(not t.continuation_ids for t in texts):
        raise ValueError("mean_continuation needs a non-empty continuation in every text")
    order = (sorted(range(len(texts)), key=lambda i: len(texts[i].ids)) if by_length
             else list(range(len(texts))))
    pad_id = lm.tokenizer.pad_token_id
    captured: dict[int, torch.Tensor] = {}
    selector: dict[str, torch.Tensor] = {}

    def make_hook(slot: int):
        def hook(_module, _args, output):
            hidden = output[0] if isinstance(output, tuple) else output
            # weights [B, P, T] select and average positions; one bmm does every row.
            captured[slot] = torch.bmm(selector["w"], hidden.float())   # [B, P, H]
        return hook

    handles = [lm.layers[layer].register_forward_hook(make_hook(slot))
               for slot, layer in enumerate(layer_list)]
    # Stop the forward pass after the deepest layer we need: the rest is wasted work.
    deepest = max(layer_list)
    stop = _StopForward()

    def stop_hook(_module, _args, _output):
        raise stop

    handles.append(lm.layers[deepest].register_forward_hook(stop_hook))
    model = base_model(lm.model)
    bar = tqdm(total=len(texts), desc=progress if isinstance(progress, str) else "extracting",
               unit="text", disable=not progress, leave=False)
    try:
        for start in range(0, len(texts), batch_size):
            rows = order[start:start + batch_size]
            chunk = [texts[i] for i in rows]
            width = max(len(t.ids) for t in chunk)
            ids = torch.full((len(chunk), width), pad_id, dtype=torch.long)
            mask = torch.zeros((len(chunk), width), dtype=torch.long)
            weights = torch.zeros((len(chunk), len(positions), width), dtype=torch.float32)
            for row, text in enumerate(chunk):
                n = len(text.ids)
                ids[row, :n] = torch.tensor(text.ids)
                mask[row, :n] = 1
                for slot, position in enumerate(positions):
                    if position == "last":
                        weights[row, slot, n - 1] = 1.0
                    else:
                        k = len(text.input_ids)
                        weights[row, slot, k:n] = 1.0 / (n - k)
            selector["w"] = weights
            captured.clear()
            with contextlib.suppress(_StopForward):
                model(input_ids=ids, attention_mask=mask, use_cache=False)
            index = torch.tensor(rows)
            for slot in range(len(layer_list)):
                for p_slot, position in enumerate(positions):
                    out[position][index, slot] = captured[slot][:, p_slot]
            bar.update(len(chunk))
    finally:
        for h in handles:
            h.remove()
        bar.close()
    return out


class _StopForward(Exception):
    """Raised by a hook to end a forward pass early (everything needed is captured)."""


@torch.inference_mode()
def mean_token_norms(lm: LoadedModel, texts: Sequence[PieceIds], batch_size: int = 16) -> list[float]:
    """Mean |h_L| per layer over every real token except each text's first.

    The first position is an attention sink whose norm is many times the typical one;
    including it would make the steering scale depend on how many texts there are.
    """
    sums = torch.zeros(lm.num_layers, dtype=torch.float64)
    count = 0
    pad_id = lm.tokenizer.pad_token_id
    state: dict[str, torch.Tensor] = {}

    def make_hook(layer: int):
        def hook(_module, _args, output):
            hidden = output[0] if isinstance(output, tuple) else output
            norms = hidden.float().norm(dim=-1) * state["w"]
            sums[layer] += norms.sum().double()
        return hook

    handles = [block.register_forward_hook(make_hook(i)) for i, block in enumerate(lm.layers)]
    try:
        for start in range(0, len(texts), batch_size):
            chunk = texts[start:start + batch_size]
            width = max(len(t.ids) for t in chunk)
            ids = torch.full((len(chunk), width), pad_id, dtype=torch.long)
            mask = torch.zeros((len(chunk), width), dtype=torch.long)
            for row, text in enumerate(chunk):
                ids[row, :len(text.ids)] = torch.tensor(text.ids)
                mask[row, :len(text.ids)] = 1
            w = mask.float()
            w[:, 0] = 0.0
            state["w"] = w
            count += int(w.sum())
            base_model(lm.model)(input_ids=ids, attention_mask=mask, use_cache=False)
    finally:
        for h in handles:
            h.remove()
    return (sums / max(count, 1)).tolist()
