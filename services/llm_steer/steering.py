"""Applying steering: h' = h + alpha * s_L * v_L at the output of decoder block L.

Forward hooks on the blocks, no model surgery. For one forward call we precompute, per
steered layer, a [batch, hidden] offset (the sum over concepts of alpha * s_L * v_L for
each row), so rows of one batch can carry different alphas and the hook is one add.
The hooks add the offset at every position the call processes; with a KV cache the
prompt's positions are steered once in the prefill and each new token in its step, which
is the same as steering the whole sequence without a cache.

Nothing here keeps state between requests: the offsets and the condition gates belong
to one :class:`SteeringPlan`, made for one request and dropped after it.
"""
from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import torch

from schemas.llm import Steering
from services.llm_steer.errors import LlmError
from services.llm_steer.vectors import SteeringVector


class SteeringError(LlmError):
    """A steering setting the service cannot apply (unknown concept, alpha out of range)."""


def validate_steering(steering: Steering, vectors: Mapping[str, SteeringVector],
                      num_layers: int, alpha_limit: float) -> None:
    concepts = set(steering.alpha) | set(steering.layer_alpha)
    if steering.condition is not None:
        concepts.add(steering.condition.concept)
    unknown = sorted(c for c in concepts if c not in vectors)
    if unknown:
        raise SteeringError("unknown_concept",
                            f"no steering vector for {unknown}; known: {sorted(vectors)}")
    for concept, alpha in steering.alpha.items():
        if abs(alpha) > alpha_limit:
            raise SteeringError("alpha_out_of_range",
                                f"alpha {alpha} for {concept!r} is outside [-{alpha_limit}, {alpha_limit}]")
    for concept, per_layer in steering.layer_alpha.items():
        for layer, alpha in per_layer.items():
            if abs(alpha) > alpha_limit:
                raise SteeringError("alpha_out_of_range",
                                    f"alpha {alpha} for {concept!r} at layer {layer} is outside "
                                    f"[-{alpha_limit}, {alpha_limit}]")
            if not 0 <= layer < num_layers:
                raise SteeringError("bad_layer", f"layer {layer} is outside 0..{num_layers - 1}")
    for layer in steering.layers or []:
        if not 0 <= layer < num_layers:
            raise SteeringError("bad_layer", f"layer {layer} is outside 0..{num_layers - 1}")
    if steering.condition is not None and steering.condition.layer is not None \
            and not 0 <= steering.condition.layer < num_layers:
        raise SteeringError("bad_layer", f"condition layer {steering.condition.layer} is outside "
                                         f"0..{num_layers - 1}")


def layer_alphas(steering: Steering, default_layers: Sequence[int]) -> dict[str, dict[int, float]]:
    """{concept: {layer: alpha}} with zeros dropped: the one meaning of a Steering."""
    layers = list(steering.layers) if steering.layers is not None else list(default_layers)
    out: dict[str, dict[int, float]] = {}
    for concept, alpha in steering.alpha.items():
        if concept in steering.layer_alpha or alpha == 0:
            continue
        out[concept] = {layer: float(alpha) for layer in layers}
    for concept, per_layer in steering.layer_alpha.items():
        nonzero = {int(layer): float(a) for layer, a in per_layer.items() if a != 0}
        if nonzero:
            out[concept] = nonzero
    return out


def steering_key(steering: Steering | None, default_layers: Sequence[int],
                 vectors: Mapping[str, SteeringVector]) -> tuple:
    """Hashable identity of what a steering setting does to the activations (cache key).

    Includes each vector's content id, so retraining a concept invalidates cached KV.
    """
    if steering is None:
        return ()
    effective = layer_alphas(steering, default_layers)
    return tuple(sorted((c, vectors[c].vector_id, tuple(sorted(d.items())))
                        for c, d in effective.items()))


@dataclass
class SteeringPlan:
    """Per-layer [batch, hidden] offsets for one forward call (or one decode loop)."""

    offsets: dict[int, torch.Tensor]

    @classmethod
    def build(cls, rows: Sequence[Steering | None], vectors: Mapping[str, SteeringVector],
              scales: Sequence[float], default_layers: Sequence[int], hidden: int,
              dtype: torch.dtype) -> SteeringPlan:
        offsets: dict[int, torch.Tensor] = {}
        for row, steering in enumerate(rows):
            if steering is None:
                continue
            for concept, per_layer in layer_alphas(steering, default_layers).items():
                v = vectors[concept].directions
                for layer, alpha in per_layer.items():
                    if layer not in offsets:
                        offsets[layer] = torch.zeros(len(rows), hidden, dtype=torch.float32)
                    offsets[layer][row] += alpha * float(scales[layer]) * v[layer].float()
        return cls({layer: t.to(dtype) for layer, t in offsets.items()})

    @property
    def empty(self) -> bool:
        return not self.offsets

    def select(self, rows: torch.Tensor | Sequence[int]) -> SteeringPlan:
        index = torch.as_tensor(rows, dtype=torch.long)
        return SteeringPlan({layer: t.index_select(0, index) for layer, t in self.offsets.items()})

    def repeat(self, n: int) -> SteeringPlan:
        return SteeringPlan({layer: t.repeat(n, 1) for layer, t in self.offsets.items()})

    @contextlib.contextmanager
    def applied(self, blocks: torch.nn.ModuleList) -> Iterator[None]:
        """Hooks for the duration of the block; always removed, even on error."""
        handles = []
        try:
            for layer, offset in self.offsets.items():
                handles.append(blocks[layer].register_forward_hook(_make_hook(offset)))
            yield
        finally:
            for h in handles:
                h.remove()


def _make_hook(offset: torch.Tensor):
    delta = offset.unsqueeze(1)            # [B, 1, H]: every position of each row

    def hook(_module, _args, output):
        if isinstance(output, tuple):
            return (output[0] + delta,) + tuple(output[1:])
        return output + delta
    return hook
