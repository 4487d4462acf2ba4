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
import inspect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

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
                   progress: bool | str = False,
                   share_prefix: bool | None = False) -> torch.Tensor:
    """Hidden states [len(texts), len(layers), hidden] (float32) at ``position``.

    ``last``: the last real token of each text. ``mean_continuation``: the mean over the
    continuation's tokens (every text must have one). ``share_prefix``: as in
    :func:`extract_hidden_at`.
    """
    return extract_hidden_at(lm, texts, (position,), batch_size=batch_size, layers=layers,
                             progress=progress, share_prefix=share_prefix)[position]


@torch.inference_mode()
def extract_hidden_at(lm: LoadedModel, texts: Sequence[PieceIds], positions: Sequence[str],
                      batch_size: int = 16, layers: Sequence[int] | None = None,
                      progress: bool | str = False,
                      by_length: bool = False,
                      share_prefix: bool | None = False) -> dict[str, torch.Tensor]:
    """:func:`extract_hidden` at several token positions from one forward pass per batch.

    ``by_length``: batch texts of similar length together (less padding; the rows come
    back in the order given). Padding is masked, so the values do not depend on it.

    ``share_prefix``: run each distinct input once, keep its KV cache, and run only the
    continuations against it (:func:`_extract_shared_prefix`); the values are the same
    up to float rounding. ``None`` does so when some input is shared and every text has
    a continuation (training pairs: 2 texts per input, N x N pairing: 2N).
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
    every_continued = all(t.continuation_ids for t in texts)
    if share_prefix is None:
        share_prefix = every_continued and len({t.input_ids for t in texts}) < len(texts)
    if share_prefix and not every_continued:
        raise ValueError("share_prefix needs a non-empty continuation in every text")
    order = (sorted(range(len(texts)), key=lambda i: len(texts[i].ids)) if by_length
             else list(range(len(texts))))
    pad_id = lm.tokenizer.pad_token_id
    captured: dict[int, torch.Tensor] = {}
    selector: dict[str, torch.Tensor | None] = {}

    def make_hook(slot: int):
        def hook(_module, _args, output):
            w = selector["w"]
            if w is None:          # a prefix pass: only its KV cache is wanted
                return
            hidden = output[0] if isinstance(output, tuple) else output
            # weights [B, P, T] select and average positions; one bmm does every row.
            captured[slot] = torch.bmm(w, hidden.float())   # [B, P, H]
        return hook

    handles = [lm.layers[layer].register_forward_hook(make_hook(slot))
               for slot, layer in enumerate(layer_list)]
    # Stop the forward pass after the deepest layer we need: the rest is wasted work.
    deepest = max(layer_list)
    handles.append(stop_after(lm.layers[deepest]))
    model = base_model(lm.model)
    bar = tqdm(total=len(texts), desc=progress if isinstance(progress, str) else "extracting",
               unit="text", disable=not progress, leave=False)
    try:
        if share_prefix:
            _extract_shared_prefix(model, texts, positions, len(layer_list), deepest, pad_id,
                                   batch_size, selector, captured, out, bar)
            return out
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
            with contextlib.suppress(StopForward):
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


class StopForward(Exception):
    """Raised by a hook to end a forward pass early (everything needed is captured)."""


def stop_after(block: torch.nn.Module):
    """A hook on ``block`` that ends the forward pass there (raises :class:`StopForward`:
    run the model under ``contextlib.suppress(StopForward)``); returns its handle."""
    def hook(_module, _args, _output):
        raise StopForward
    return block.register_forward_hook(hook)


# Bounds of the shared-prefix path: prefix tokens whose KV is held at once (~46 KB per
# token on the default model: 30 layers x keys and values x 3 KV heads x 64), and rows per
# continuation pass as a multiple of ``batch_size`` (continuations are short, and a
# forward pass has a fixed Python cost per layer that more rows amortise).
PREFIX_BLOCK_TOKENS = 2048
CONTINUATION_ROWS_PER_BATCH = 4


def _extract_shared_prefix(model: torch.nn.Module, texts: Sequence[PieceIds],
                           positions: Sequence[str], n_slots: int, deepest: int, pad_id: int,
                           batch_size: int, selector: dict, captured: dict[int, torch.Tensor],
                           out: dict[str, torch.Tensor], bar) -> None:
    """Each distinct input once, its KV cache kept; then only the continuations.

    Attention is causal, so an input's keys and values do not depend on what follows it:
    running "input + continuation" for every continuation recomputes the same prefix
    (the N x N pairing of the paper's junk-healthy set is 24.2k tokens run whole, 11.6k
    this way: 27 inputs once, then 1,458 continuations). A continuation row gets its own
    input's cached keys/values (gathered per row, so rows of different inputs share a
    batch), the attention mask of that input (right padding inside the prefix block
    stays masked), and the positions that follow its input's real length: the same
    arithmetic as the full pass, up to float rounding of the batched matmuls.
    """
    from transformers.cache_utils import DynamicCache

    # transformers 5 renamed past_key_values to cache (the old name warns); as the engine.
    cache_kw = ("cache" if "cache" in inspect.signature(model.forward).parameters
                else "past_key_values")
    groups: dict[tuple[int, ...], list[int]] = {}
    for i, text in enumerate(texts):
        groups.setdefault(text.input_ids, []).append(i)
    blocks: list[list[tuple[int, ...]]] = [[]]
    for prefix in sorted(groups, key=len):
        if blocks[-1] and (len(blocks[-1]) + 1) * len(prefix) > PREFIX_BLOCK_TOKENS:
            blocks.append([])
        blocks[-1].append(prefix)
    rows_per_batch = max(1, batch_size * CONTINUATION_ROWS_PER_BATCH)
    for block in blocks:
        # 1. The block's inputs, right-padded, in one pass that fills a fresh cache.
        p_width = max(len(p) for p in block)
        p_ids = torch.full((len(block), p_width), pad_id, dtype=torch.long)
        p_mask = torch.zeros((len(block), p_width), dtype=torch.long)
        for row, prefix in enumerate(block):
            p_ids[row, :len(prefix)] = torch.tensor(prefix)
            p_mask[row, :len(prefix)] = 1
        prefix_cache = DynamicCache()
        selector["w"] = None
        with contextlib.suppress(StopForward):
            model(input_ids=p_ids, attention_mask=p_mask, use_cache=True,
                  **{cache_kw: prefix_cache})
        # DynamicLayer tensors [rows, kv heads, width, head dim], blocks 0..deepest
        layers: list[Any] = list(prefix_cache.layers[:deepest + 1])
        keys: list[torch.Tensor] = [layer.keys for layer in layers]
        values: list[torch.Tensor] = [layer.values for layer in layers]
        p_len = p_mask.sum(-1)
        # 2. Every continuation of those inputs, shortest first (little padding).
        rows = sorted(((g, i) for g, prefix in enumerate(block) for i in groups[prefix]),
                      key=lambda r: len(texts[r[1]].continuation_ids))
        for start in range(0, len(rows), rows_per_batch):
            chunk = rows[start:start + rows_per_batch]
            g_index = torch.tensor([g for g, _ in chunk])
            width = max(len(texts[i].continuation_ids) for _, i in chunk)
            ids = torch.full((len(chunk), width), pad_id, dtype=torch.long)
            c_mask = torch.zeros((len(chunk), width), dtype=torch.long)
            weights = torch.zeros((len(chunk), len(positions), width), dtype=torch.float32)
            for row, (_, i) in enumerate(chunk):
                n = len(texts[i].continuation_ids)
                ids[row, :n] = torch.tensor(texts[i].continuation_ids)
                c_mask[row, :n] = 1
                for slot, position in enumerate(positions):
                    if position == "last":
                        weights[row, slot, n - 1] = 1.0
                    else:
                        weights[row, slot, :n] = 1.0 / n
            cache = DynamicCache()
            for layer in range(deepest + 1):
                cache.update(keys[layer].index_select(0, g_index),
                             values[layer].index_select(0, g_index), layer)
            mask = torch.cat([p_mask.index_select(0, g_index), c_mask], dim=1)
            pos = p_len.index_select(0, g_index)[:, None] + torch.arange(width)[None, :]
            selector["w"] = weights
            captured.clear()
            with contextlib.suppress(StopForward):
                model(input_ids=ids, attention_mask=mask, position_ids=pos, use_cache=True,
                      **{cache_kw: cache})
            index = torch.tensor([i for _, i in chunk])
            for slot in range(n_slots):
                for p_slot, position in enumerate(positions):
                    out[position][index, slot] = captured[slot][:, p_slot]
            bar.update(len(chunk))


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
