"""Can a concept dataset be trusted? Per-layer held-out statistics and a surface control.

``steerposer vectors check CONCEPT`` (and ``bench/`` scripts, tests) call
:func:`check_dataset`. For the pairs of a dataset it reports, per layer L (block outputs,
the project's convention, docs/steering.md):

* ``explained_variance``: of the first principal component of the midpoint-centred
  pairs (what training keeps, paper Fig. 7), in-sample;
* ``pair_accuracy``: the share of pairs whose compliant text projects higher, in-sample
  (what the vector's sidecar records);
* ``heldout_accuracy``: the same, but each pair is scored by a direction fitted on the
  *other* folds (k-fold over pairs, every pair held out once). In-sample accuracy of a
  direction fitted in 576 dimensions on 45 pairs flatters; this one does not;
* the **surface control**: the same pipeline on the continuations as bags of
  context-free words. Every distinct continuation token is read alone (after a neutral
  frame), and a text's surface state at layer L is the mean of its tokens' states there:
  which words occur, as far as layer L makes of each word on its own, and nothing of the
  input, the words' order or their context (``surface_explained_variance``,
  ``surface_heldout_accuracy``). ``surface_agreement`` is, per layer, the |correlation|
  over pairs between the pair's score on the layer's first component and on the
  surface's. A high explained variance at a layer whose pair scores follow the surface
  ones (agreement near 1) is the continuations' words, not the concept: whichever words
  differ between compliant and non-compliant continuations dominate the pair
  differences there. ``words_accuracy`` is a held-out bag-of-words probe (word-count
  differences, the same first-component pipeline): how far the words alone order the
  pairs.

:func:`verdict` turns the report into the property a shipped dataset must have
(docs/steering.md, "Can a concept dataset be trusted?"): held-out accuracy at least
``min_accuracy`` at every steered layer, and no early layer whose explained variance
stands above the steered layers' (``peak_ratio``) *and* follows the surface
(``max_agreement``).

Hidden states come from :func:`services.llm_steer.extraction.extract_hidden_at` at the
token position training uses, so the numbers describe the vector ``vectors train`` makes.
"""
from __future__ import annotations

import contextlib
import random
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from services.llm_steer.extraction import (
    PieceIds,
    StopForward,
    base_model,
    extract_hidden_at,
    stop_after,
    tokenize_pair,
)
from services.llm_steer.model_loading import LoadedModel
from services.llm_steer.vectors import ContrastPair, DatasetError, fit_directions

_WORD = re.compile(r"[a-z0-9]+(?:['-][a-z0-9]+)*")


@dataclass
class DatasetCheck:
    """Per-layer statistics of one dataset (lists indexed by layer)."""

    n_pairs: int
    folds: int
    position: str
    layers: list[int]
    explained_variance: list[float]
    pair_accuracy: list[float]
    heldout_accuracy: list[float]
    #: per layer: |correlation| over pairs of the pair scores on the layer's first
    #: component and on the surface's (the continuations as bags of context-free words)
    surface_agreement: list[float]
    #: per layer: the surface's own explained variance and held-out pair accuracy
    surface_explained_variance: list[float]
    surface_heldout_accuracy: list[float]
    #: held-out bag-of-words probe over the continuations' words
    words_accuracy: float
    #: the words that most separate compliant from non-compliant continuations
    #: (word, count in compliant minus count in non-compliant), strongest first
    top_words: list[tuple[str, int]] = field(default_factory=list)
    #: per layer: explained variance and held-out accuracy with each text's outlier
    #: tokens (massive activations, outlier_masks) left out of its mean
    trimmed_explained_variance: list[float] = field(default_factory=list)
    trimmed_heldout_accuracy: list[float] = field(default_factory=list)
    #: per layer: the outlier tokens, [token, in compliant, in non-compliant texts]
    outlier_tokens: list[list] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Verdict:
    ok: bool
    reasons: list[str]
    steered_min_accuracy: float
    early_peak_layer: int
    early_peak_ratio: float
    early_peak_agreement: float


def kfold(n: int, folds: int, seed: int) -> list[list[int]]:
    """Pair indices in ``folds`` shuffled folds of near-equal size (each index once)."""
    if folds < 2 or folds > n:
        raise DatasetError(f"folds must be between 2 and the number of pairs ({n}), not {folds}")
    order = list(range(n))
    random.Random(seed).shuffle(order)
    return [order[i::folds] for i in range(folds)]


def heldout_scores(pos: torch.Tensor, neg: torch.Tensor, splits: list[list[int]]) -> np.ndarray:
    """[n_pairs, n_layers] score of each pair ((h+ - h-) . v) on a first component fitted
    without that pair's fold. ``pos``/``neg``: [n_pairs, n_layers, dim]."""
    n = pos.shape[0]
    out = np.zeros((n, pos.shape[1]))
    for test in splits:
        train = sorted(set(range(n)) - set(test))
        fit = fit_directions(pos[train], neg[train], "pca")
        v = fit["directions"].double()                      # [layers, dim]
        diffs = (pos[test] - neg[test]).double()            # [t, layers, dim]
        out[test] = torch.einsum("tld,ld->tl", diffs, v).numpy()
    return out


def _insample(pos: torch.Tensor, neg: torch.Tensor) -> tuple[dict[str, Any], np.ndarray]:
    fit = fit_directions(pos, neg, "pca")
    scores = torch.einsum("nld,ld->nl", (pos - neg).double(), fit["directions"].double())
    return fit, scores.numpy()


def _abs_corr(a: np.ndarray, b: np.ndarray) -> float:
    if a.std() == 0 or b.std() == 0:
        return 0.0
    return float(abs(np.corrcoef(a, b)[0, 1]))


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


def bag_of_words(pairs: Sequence[ContrastPair]) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """Word counts of each pair's compliant and non-compliant continuation [n, 1, vocab]."""
    vocab = sorted({w for p in pairs for t in (p.compliant, p.non_compliant) for w in words(t)})
    index = {w: i for i, w in enumerate(vocab)}
    pos = torch.zeros(len(pairs), 1, max(len(vocab), 1))
    neg = torch.zeros_like(pos)
    for i, p in enumerate(pairs):
        for w in words(p.compliant):
            pos[i, 0, index[w]] += 1
        for w in words(p.non_compliant):
            neg[i, 0, index[w]] += 1
    return pos, neg, vocab


def top_words(pairs: Sequence[ContrastPair], k: int = 8) -> list[tuple[str, int]]:
    """Words whose count differs most between compliant and non-compliant continuations."""
    pos, neg, vocab = bag_of_words(pairs)
    diff = (pos - neg).sum(dim=(0, 1))
    order = sorted(range(len(vocab)), key=lambda i: (-abs(float(diff[i])), vocab[i]))
    return [(vocab[i], int(diff[i])) for i in order[:k] if diff[i] != 0]


@torch.inference_mode()
def continuation_states(lm: LoadedModel, texts: Sequence[PieceIds], layers: Sequence[int],
                        batch_size: int = 16) -> list[torch.Tensor]:
    """Per text, the hidden states of its continuation tokens [n_tokens, len(layers), H]
    (float32) at the outputs of ``layers``: the token-level view behind
    ``extract_hidden_at``'s ``mean_continuation`` (their mean), read with the same hooks
    on the same blocks. Right-padded batches; each row keeps only its real tokens."""
    out: list[torch.Tensor] = [torch.empty(0)] * len(texts)
    pad_id = lm.tokenizer.pad_token_id
    captured: dict[int, torch.Tensor] = {}

    def make_hook(slot: int):
        def hook(_module, _args, output):
            hidden = output[0] if isinstance(output, tuple) else output
            captured[slot] = hidden.float()
        return hook

    handles = [lm.layers[layer].register_forward_hook(make_hook(slot))
               for slot, layer in enumerate(layers)]
    handles.append(stop_after(lm.layers[max(layers)]))   # the blocks after it are not read
    model = base_model(lm.model)
    order = sorted(range(len(texts)), key=lambda i: len(texts[i].ids))
    try:
        for start in range(0, len(texts), batch_size):
            rows = order[start:start + batch_size]
            width = max(len(texts[i].ids) for i in rows)
            ids = torch.full((len(rows), width), pad_id, dtype=torch.long)
            mask = torch.zeros((len(rows), width), dtype=torch.long)
            for r, i in enumerate(rows):
                ids[r, :len(texts[i].ids)] = torch.tensor(texts[i].ids)
                mask[r, :len(texts[i].ids)] = 1
            captured.clear()
            with contextlib.suppress(StopForward):
                model(input_ids=ids, attention_mask=mask, use_cache=False)
            stacked = torch.stack([captured[slot] for slot in range(len(layers))], dim=2)
            for r, i in enumerate(rows):
                k, n = len(texts[i].input_ids), len(texts[i].ids)
                out[i] = stacked[r, k:n].clone()               # [tokens, layers, H]
    finally:
        for h in handles:
            h.remove()
    return out


def pooled(states: Sequence[torch.Tensor], position: str,
           keep: Sequence[torch.Tensor] | None = None) -> torch.Tensor:
    """[n, layers, H]: each text's state at ``position`` (``last`` token, or the mean over
    the continuation, over the tokens ``keep`` [tokens, layers] marks where given)."""
    rows = []
    for i, s in enumerate(states):
        if position == "last":
            rows.append(s[-1])
        elif keep is None:
            rows.append(s.mean(0))
        else:
            w = keep[i].float()
            # a layer where every token is left out keeps them all (no empty mean)
            w = torch.where(w.sum(0, keepdim=True) > 0, w, torch.ones_like(w))
            rows.append((s * w[..., None]).sum(0) / w.sum(0)[:, None])
    return torch.stack(rows)


def outlier_masks(states: Sequence[torch.Tensor], factor: float
                  ) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Per text, which continuation tokens are *not* outliers [tokens, layers], and the
    per-layer threshold: ``factor`` x the median token norm over the whole dataset. An
    outlier is a massive activation, a token whose state is many times the typical norm
    (on the default model the first " the" of a text, ~8x from layer 2 on)."""
    norms = [s.norm(dim=-1) for s in states]                        # [tokens, layers]
    threshold = factor * torch.cat(norms).median(dim=0).values       # [layers]
    return [n <= threshold for n in norms], threshold


#: What a word is read after in the surface control: a neutral frame, so that the word is
#: not at position 0 (the attention sink, whose states are unlike any other position's).
SURFACE_FRAME = "A list of words:"


@torch.inference_mode()
def surface_states(lm: LoadedModel, texts: Sequence[PieceIds], layers: Sequence[int],
                   batch_size: int = 64) -> torch.Tensor:
    """[n, len(layers), hidden]: each text's continuation as a bag of context-free words.

    Every distinct continuation token is read once on its own after ``SURFACE_FRAME``;
    a text's surface state at layer L is the mean of its tokens' context-free states
    there. It holds which words occur, as far as each layer would make of a word alone,
    and nothing of the input or of the words' order and context."""
    frame = tokenize_pair(lm.tokenizer, SURFACE_FRAME).input_ids
    vocab = sorted({t for text in texts for t in text.continuation_ids})
    index = {t: i for i, t in enumerate(vocab)}
    alone = [PieceIds(frame, (t,)) for t in vocab]
    states = extract_hidden_at(lm, alone, ("last",), batch_size=batch_size,
                               layers=list(layers))["last"]          # [vocab, layers, H]
    rows = [states[[index[t] for t in text.continuation_ids]].mean(0) for text in texts]
    return torch.stack(rows)


def check_dataset(lm: LoadedModel, pairs: Sequence[ContrastPair], *, folds: int = 5,
                  seed: int = 0, position: str = "mean_continuation",
                  layers: Sequence[int] | None = None, batch_size: int = 16,
                  outlier_factor: float = 4.0) -> DatasetCheck:
    """The per-layer report of ``pairs`` (matched pairing, the first component)."""
    if len(pairs) < 4:
        raise DatasetError("a check needs at least 4 contrastive pairs (2 folds of 2)")
    layer_list = list(range(lm.num_layers)) if layers is None else sorted(set(layers))
    bad = [la for la in layer_list if not 0 <= la < lm.num_layers]
    if bad:
        raise DatasetError(f"layers {bad} outside 0..{lm.num_layers - 1}")
    splits = kfold(len(pairs), folds, seed)
    texts: list[PieceIds] = []
    for p in pairs:
        texts.append(tokenize_pair(lm.tokenizer, p.input, p.compliant))
        texts.append(tokenize_pair(lm.tokenizer, p.input, p.non_compliant))
    states = continuation_states(lm, texts, layer_list, batch_size=batch_size)
    hidden = pooled(states, position)
    pos, neg = hidden[0::2], hidden[1::2]
    fit, scores = _insample(pos, neg)
    held = heldout_scores(pos, neg, splits)

    # the outlier control: the same, with each text's massive-activation tokens left out
    keep, _ = outlier_masks(states, outlier_factor)
    trimmed = pooled(states, position, keep)
    t_fit, _ = _insample(trimmed[0::2], trimmed[1::2])
    t_held = heldout_scores(trimmed[0::2], trimmed[1::2], splits)
    outliers = outlier_tokens(lm, texts, keep, layer_list)

    surf = surface_states(lm, texts, layer_list)
    s_fit, s_scores = _insample(surf[0::2], surf[1::2])
    s_held = heldout_scores(surf[0::2], surf[1::2], splits)
    bow_pos, bow_neg, _ = bag_of_words(pairs)
    bow_held = heldout_scores(bow_pos, bow_neg, splits)
    n_layers = len(layer_list)

    def r4(xs) -> list[float]:
        return [round(float(x), 4) for x in xs]

    return DatasetCheck(
        n_pairs=len(pairs), folds=folds, position=position, layers=layer_list,
        explained_variance=r4(fit["explained_variance"]),
        pair_accuracy=r4(fit["pair_accuracy"]),
        heldout_accuracy=r4((held[:, i] > 0).mean() for i in range(n_layers)),
        surface_agreement=r4(_abs_corr(scores[:, i], s_scores[:, i]) for i in range(n_layers)),
        surface_explained_variance=r4(s_fit["explained_variance"]),
        surface_heldout_accuracy=r4((s_held[:, i] > 0).mean() for i in range(n_layers)),
        words_accuracy=round(float((bow_held[:, 0] > 0).mean()), 4),
        top_words=top_words(pairs),
        trimmed_explained_variance=r4(t_fit["explained_variance"]),
        trimmed_heldout_accuracy=r4((t_held[:, i] > 0).mean() for i in range(n_layers)),
        outlier_tokens=outliers)


def outlier_tokens(lm: LoadedModel, texts: Sequence[PieceIds], keep: Sequence[torch.Tensor],
                   layers: Sequence[int]) -> list[list]:
    """Per layer, the tokens that are outliers there: [[token, in compliant texts, in
    non-compliant texts], ...], most frequent first (at most 5)."""
    out = []
    for slot in range(len(layers)):
        counts: dict[str, list[int]] = {}
        for i, t in enumerate(texts):
            for j in torch.nonzero(~keep[i][:, slot]).flatten().tolist():
                word = lm.tokenizer.decode([t.continuation_ids[j]])
                counts.setdefault(word, [0, 0])[i % 2] += 1
        ranked = sorted(counts.items(), key=lambda kv: (-sum(kv[1]), kv[0]))[:5]
        out.append([[w, c[0], c[1]] for w, c in ranked])
    return out


def verdict(check: DatasetCheck, steered: Sequence[int], *, min_accuracy: float = 0.9,
            peak_ratio: float = 1.5, max_agreement: float = 0.5) -> Verdict:
    """Does the dataset have the property docs/steering.md asks of a shipped one?

    1. held-out accuracy >= ``min_accuracy`` at every steered layer that was checked;
    2. no early layer (before the first steered one) whose explained variance is more than
       ``peak_ratio`` times the steered layers' largest *and* is the continuations' words:
       its pair scores follow the context-free surface (``surface_agreement`` >
       ``max_agreement``), or the peak goes (ratio <= ``peak_ratio``) once the texts'
       outlier tokens are left out (``trimmed_explained_variance``).
    """
    at = {layer: i for i, layer in enumerate(check.layers)}
    steered_idx = [at[la] for la in steered if la in at]
    if not steered_idx:
        raise DatasetError(f"none of the steered layers {list(steered)} was checked")
    first = min(steered)
    early_idx = [i for la, i in at.items() if la < first]
    reasons = []
    acc = min(check.heldout_accuracy[i] for i in steered_idx)
    if acc < min_accuracy:
        worst = [check.layers[i] for i in steered_idx if check.heldout_accuracy[i] < min_accuracy]
        reasons.append(f"held-out pair accuracy {acc:.2f} < {min_accuracy} at steered layer(s) {worst}")
    top = max(check.explained_variance[i] for i in steered_idx) or 1e-12
    trimmed = check.trimmed_explained_variance or check.explained_variance
    top_trimmed = max(trimmed[i] for i in steered_idx) or 1e-12
    peak_layer, ratio, agree = -1, 0.0, 0.0
    if early_idx:
        i = max(early_idx, key=lambda j: check.explained_variance[j])
        peak_layer, ratio = check.layers[i], check.explained_variance[i] / top
        agree = check.surface_agreement[i]
        for j in sorted(early_idx, key=lambda j: -check.explained_variance[j]):
            r = check.explained_variance[j] / top
            if r <= peak_ratio:
                break
            follows = check.surface_agreement[j] > max_agreement
            carried = trimmed[j] / top_trimmed <= peak_ratio
            if not (follows or carried):
                continue
            peak_layer, ratio, agree = check.layers[j], r, check.surface_agreement[j]
            why = []
            if follows:
                why.append(f"its pair scores follow the continuations' context-free words "
                           f"(agreement {agree:.2f} > {max_agreement})")
            if carried:
                tokens = check.outlier_tokens[j] if check.outlier_tokens else []
                listed = ", ".join(f"{w!r} {a}/{b}" for w, a, b in tokens)
                why.append(f"it goes without the texts' outlier tokens (explained variance "
                           f"{trimmed[j]:.2f}; outliers, in compliant/non-compliant texts: "
                           f"{listed or 'none'})")
            reasons.append(f"early layer {peak_layer}: explained variance "
                           f"{check.explained_variance[j]:.2f} is {r:.1f}x the steered layers' "
                           f"{top:.2f}, and it is the continuations' words: " + "; ".join(why))
            break
    return Verdict(not reasons, reasons, acc, peak_layer, round(ratio, 3), agree)


def plot_checks(checks: dict[str, DatasetCheck], path, steered: Sequence[int] = ()) -> None:
    """One PNG: per concept, explained variance (top) and held-out pair accuracy (bottom)
    per layer, the surface's explained variance dashed, the steered band shaded."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for i, (name, c) in enumerate(checks.items()):
        colour = f"C{i}"
        top.plot(c.layers, c.explained_variance, "-o", ms=3, color=colour, label=name)
        top.plot(c.layers, c.surface_explained_variance, "--", lw=0.8, color=colour)
        bottom.plot(c.layers, c.heldout_accuracy, "-o", ms=3, color=colour, label=name)
    for ax in (top, bottom):
        if steered:
            ax.axvspan(min(steered) - 0.5, max(steered) + 0.5, color="0.9", zorder=0)
        ax.grid(alpha=0.3)
    top.set_ylabel("explained variance, 1st component")
    top.set_title("dashed: the surface (the continuations as context-free words); "
                  "grey: steered layers", fontsize=9)
    bottom.set_ylabel("held-out pair accuracy")
    bottom.axhline(0.9, color="k", lw=0.8, ls=":")
    bottom.set_xlabel("layer (output of decoder block L)")
    bottom.set_ylim(0.4, 1.02)
    top.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
