"""Steering vectors: training from contrastive pairs, storage, and export.

Training (paper III.C): for each contrastive pair, read the hidden state of the compliant
and of the non-compliant text at every layer, centre the two on their own midpoint, and
take the first principal component of all centred rows per layer. Centring on the pair's
midpoint removes what the pair has in common (topic, syntax, length), so the variance
left is the concept. The component is a unit vector whose sign is fixed so that the
compliant text projects higher; we keep its explained-variance ratio (paper Fig. 7) and
the second component (Fig. 8). ``mean_diff`` (CAA) is the mean of h+ - h-, unit-normed.

Storage: ``<data_dir>/vectors/<concept>.safetensors`` with ``directions`` and ``second``
[num_layers, hidden] (unit rows; row L = output of block L) and a JSON sidecar (model
identity, method, token position, dataset hash, explained variance per layer, ...).
``vector_id`` is a content hash of the tensors and model identity: a projection recorded
with a vector_id is valid exactly as long as the file is unchanged.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from services.llm_steer.extraction import (
    TOKEN_POSITIONS,
    PieceIds,
    extract_hidden,
    tokenize_pair,
)
from services.llm_steer.model_loading import LoadedModel

Method = Literal["pca", "mean_diff"]
METHODS: tuple[str, ...] = ("pca", "mean_diff")
PAIRINGS: tuple[str, ...] = ("matched", "all")
LAYER_CONVENTION = "row L = output of decoder block L = transformers hidden_states[L+1]"
CONCEPT_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
DATASET_KEYS = ("input", "compliant_continuation", "non_compliant_continuation")
FORMAT_VERSION = 1


class DatasetError(ValueError):
    """A concept dataset that is not in the paper's format; the message says where."""


class VectorError(ValueError):
    """A vector file that is missing, malformed, or made for another model."""


@dataclass(frozen=True)
class ContrastPair:
    input: str
    compliant: str
    non_compliant: str


def load_dataset(path: str | Path) -> tuple[list[ContrastPair], str]:
    """Read a dataset file; returns the pairs and the sha256 of the file's bytes."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"dataset {p} does not exist")
    raw = p.read_bytes()
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as e:
        raise DatasetError(f"dataset {p} is not valid JSON: {e}") from None
    return parse_pairs(data, str(p)), hashlib.sha256(raw).hexdigest()


def parse_pairs(data: Any, where: str = "dataset") -> list[ContrastPair]:
    if not isinstance(data, list) or not data:
        raise DatasetError(f"{where} must be a non-empty JSON list of objects with keys {DATASET_KEYS}")
    pairs = []
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise DatasetError(f"{where}[{i}] is not an object")
        missing = [k for k in DATASET_KEYS if not isinstance(item.get(k), str) or not item[k].strip()]
        if missing:
            raise DatasetError(f"{where}[{i}] lacks non-empty string(s) {missing}")
        pairs.append(ContrastPair(item["input"], item["compliant_continuation"],
                                  item["non_compliant_continuation"]))
    return pairs


def pairs_hash(pairs: Sequence[ContrastPair]) -> str:
    h = hashlib.sha256()
    for p in pairs:
        h.update(json.dumps([p.input, p.compliant, p.non_compliant]).encode())
    return h.hexdigest()


def expand_pairs(pairs: Sequence[ContrastPair], pairing: str) -> list[ContrastPair]:
    """``matched``: each input with its own continuations. ``all``: the N x N pairing the
    paper describes: every input with every (compliant, non-compliant) continuation pair,
    which multiplies the data and decorrelates continuations from their inputs."""
    if pairing == "matched":
        return list(pairs)
    if pairing == "all":
        return [ContrastPair(a.input, b.compliant, b.non_compliant) for a in pairs for b in pairs]
    raise DatasetError(f"pairing {pairing!r}: expected one of {PAIRINGS}")


@dataclass
class SteeringVector:
    concept: str
    directions: torch.Tensor          # [num_layers, hidden], unit rows
    second: torch.Tensor              # [num_layers, hidden], unit rows
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def vector_id(self) -> str:
        return self.meta["vector_id"]

    @property
    def num_layers(self) -> int:
        return int(self.directions.shape[0])

    @property
    def explained_variance(self) -> list[float]:
        return list(self.meta.get("explained_variance", []))


def content_id(concept: str, directions: torch.Tensor, second: torch.Tensor, model_id: str) -> str:
    h = hashlib.sha256()
    h.update(model_id.encode())
    h.update(directions.float().contiguous().numpy().tobytes())
    h.update(second.float().contiguous().numpy().tobytes())
    return f"{concept}-{h.hexdigest()[:16]}"


def _fix_sign(v: torch.Tensor, diffs: torch.Tensor) -> torch.Tensor:
    """Flip v so the compliant text projects higher on average (ties: first nonzero > 0)."""
    score = float((diffs @ v).mean())
    if score < 0 or (score == 0 and float(v[torch.nonzero(v)[0, 0]]) < 0):
        return -v
    return v


def fit_directions(pos: torch.Tensor, neg: torch.Tensor, method: str) -> dict[str, Any]:
    """Per-layer directions from hidden states pos/neg [N, num_layers, hidden] (float32).

    Returns directions, second [num_layers, hidden] and per-layer statistics.
    """
    if method not in METHODS:
        raise ValueError(f"method {method!r}: expected one of {METHODS}")
    n, num_layers, hidden = pos.shape
    pos64, neg64 = pos.double(), neg.double()
    directions = torch.zeros(num_layers, hidden, dtype=torch.float64)
    second = torch.zeros(num_layers, hidden, dtype=torch.float64)
    evr, evr2, accuracy, mean_diff_norm, separation = [], [], [], [], []
    for layer in range(num_layers):
        p, q = pos64[:, layer], neg64[:, layer]
        diffs = p - q                                      # [N, H]
        mid = (p + q) / 2
        centred = torch.cat([p - mid, q - mid])            # rows are +-diff/2
        # Rows come in +-pairs, so their mean is exactly zero: PCA is an SVD of them.
        _, s, vh = torch.linalg.svd(centred, full_matrices=False)
        var = s ** 2
        total = float(var.sum()) or 1.0
        evr.append(float(var[0]) / total)
        evr2.append(float(var[1]) / total if len(var) > 1 else 0.0)
        mean_diff = diffs.mean(0)
        mean_diff_norm.append(float(mean_diff.norm()))
        if method == "pca":
            v1 = vh[0]
            v2 = vh[1] if vh.shape[0] > 1 else torch.zeros(hidden, dtype=torch.float64)
        else:
            norm = mean_diff.norm()
            v1 = mean_diff / norm if norm > 0 else vh[0]
            # The second direction for mean_diff: the top component of what v1 leaves.
            resid = centred - (centred @ v1)[:, None] * v1[None, :]
            _, _, vh_r = torch.linalg.svd(resid, full_matrices=False)
            v2 = vh_r[0]
        v1 = _fix_sign(v1 / v1.norm(), diffs)
        v2 = _fix_sign(v2 / v2.norm(), diffs) if v2.norm() > 0 else v2
        directions[layer], second[layer] = v1, v2
        proj = diffs @ v1
        accuracy.append(float((proj > 0).double().mean()))
        # Separation: mean projected gap in units of the pooled spread of the projections.
        spread = torch.cat([p @ v1, q @ v1]).std()
        separation.append(float(proj.mean() / spread) if spread > 0 else 0.0)
    return {
        "directions": directions.float(), "second": second.float(),
        "explained_variance": evr, "explained_variance_second": evr2,
        "pair_accuracy": accuracy, "mean_diff_norm": mean_diff_norm, "separation": separation,
    }


def train_vector(lm: LoadedModel, concept: str, pairs: Sequence[ContrastPair], *,
                 method: str = "pca", position: str = "last", pairing: str = "matched",
                 batch_size: int = 16, dataset_hash: str | None = None,
                 dataset_path: str | None = None, progress: bool = False,
                 share_prefix: bool | None = None) -> SteeringVector:
    """Fit ``concept``'s vector on ``pairs`` (see the module doc).

    ``share_prefix``: compute each input's prefix once and only the continuations after it
    (``None``: whenever inputs repeat, which they always do in training: each has two
    continuations, and 2N under the N x N pairing); ``False`` runs every text whole.
    """
    if not CONCEPT_RE.match(concept):
        raise DatasetError(f"concept name {concept!r}: letters, digits, '_', '-', '.', at most 64")
    if method not in METHODS:
        raise DatasetError(f"method {method!r}: expected one of {METHODS}")
    if position not in TOKEN_POSITIONS:
        raise DatasetError(f"token position {position!r}: expected one of {TOKEN_POSITIONS}")
    if len(pairs) < 2:
        raise DatasetError("training needs at least 2 contrastive pairs")
    expanded = expand_pairs(pairs, pairing)
    texts: list[PieceIds] = []
    for pair in expanded:
        texts.append(tokenize_pair(lm.tokenizer, pair.input, pair.compliant))
        texts.append(tokenize_pair(lm.tokenizer, pair.input, pair.non_compliant))
    hidden = extract_hidden(lm, texts, position=position, batch_size=batch_size,
                            progress=f"training {concept}" if progress else False,
                            share_prefix=share_prefix)
    fit = fit_directions(hidden[0::2], hidden[1::2], method)
    directions, second = fit.pop("directions"), fit.pop("second")
    meta = {
        "format": FORMAT_VERSION,
        "concept": concept,
        "model_id": lm.model_id,
        "num_layers": lm.num_layers,
        "hidden_size": lm.hidden_size,
        "layer_convention": LAYER_CONVENTION,
        "method": method,
        "token_position": position,
        "pairing": pairing,
        "dataset_hash": dataset_hash or pairs_hash(pairs),
        "dataset_path": dataset_path,
        "n_pairs": len(pairs),
        "n_training_pairs": len(expanded),
        "created_at": datetime.now(UTC).isoformat(),
        **fit,
    }
    meta["vector_id"] = content_id(concept, directions, second, lm.model_id)
    return SteeringVector(concept, directions, second, meta)


# ------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------
def vector_paths(vectors_dir: Path, concept: str) -> tuple[Path, Path]:
    return vectors_dir / f"{concept}.safetensors", vectors_dir / f"{concept}.json"


def save_vector(vector: SteeringVector, vectors_dir: Path) -> Path:
    vectors_dir.mkdir(parents=True, exist_ok=True)
    tensors_path, meta_path = vector_paths(vectors_dir, vector.concept)
    # Write both beside their final names, then rename: a reader never sees a torn pair
    # whose sidecar describes other tensors (the vector_id ties them together too).
    tmp_t = tensors_path.with_suffix(".safetensors.tmp")
    tmp_m = meta_path.with_suffix(".json.tmp")
    save_file({"directions": vector.directions.contiguous(), "second": vector.second.contiguous()},
              str(tmp_t), metadata={"vector_id": vector.vector_id, "concept": vector.concept})
    tmp_m.write_text(json.dumps(vector.meta, indent=2))
    os.replace(tmp_t, tensors_path)
    os.replace(tmp_m, meta_path)
    return tensors_path


def load_vector(path: Path) -> SteeringVector:
    tensors_path = path if path.suffix == ".safetensors" else path.with_suffix(".safetensors")
    meta_path = tensors_path.with_suffix(".json")
    if not tensors_path.is_file() or not meta_path.is_file():
        raise VectorError(f"vector {tensors_path} or its sidecar {meta_path.name} is missing")
    try:
        tensors = load_file(str(tensors_path))
        meta = json.loads(meta_path.read_text())
    except Exception as e:  # safetensors raises its own types; name the file
        raise VectorError(f"cannot read vector {tensors_path}: {e}") from None
    if "directions" not in tensors or "second" not in tensors:
        raise VectorError(f"{tensors_path} lacks the 'directions'/'second' tensors")
    vector = SteeringVector(meta.get("concept", tensors_path.stem), tensors["directions"],
                            tensors["second"], meta)
    expected = content_id(vector.concept, vector.directions, vector.second, meta.get("model_id", ""))
    if meta.get("vector_id") != expected:
        raise VectorError(f"{tensors_path}: sidecar vector_id {meta.get('vector_id')!r} does not "
                          f"match the tensors ({expected}); retrain or restore the pair")
    return vector


def load_all(vectors_dir: Path) -> tuple[dict[str, SteeringVector], dict[str, str]]:
    """Every readable vector in the folder, and an error message per unreadable one."""
    vectors: dict[str, SteeringVector] = {}
    errors: dict[str, str] = {}
    if not vectors_dir.is_dir():
        return vectors, errors
    for path in sorted(vectors_dir.glob("*.safetensors")):
        try:
            v = load_vector(path)
            vectors[v.concept] = v
        except VectorError as e:
            errors[path.stem] = str(e)
    return vectors, errors


# ------------------------------------------------------------------------------------
# llama.cpp control vectors
# ------------------------------------------------------------------------------------
def export_control_vector(vector: SteeringVector, path: Path, scales: Sequence[float],
                          layers: Sequence[int], model_hint: str = "llama") -> list[int]:
    """Write a llama.cpp control vector (GGUF, ``general.architecture = controlvector``).

    llama.cpp adds the tensor ``direction.N`` to the output of its layer N (0-based;
    ``llama_adapter_cvec::apply`` stores the data for direction.N in ``tensors[N]``,
    applied after block N). That is our layer L = N, so the names use our index as is;
    llama.cpp has no slot for the output of block 0 (``direction.0`` is invalid), so a
    vector there cannot be exported. Other tools that count ``hidden_states`` indices
    (embeddings = 0) are one higher; that is the offset to mind when importing theirs.

    Each tensor is ``s_L * v_L`` so ``--control-vector-scaled FILE ALPHA`` in llama.cpp
    means the same alpha as ours. Returns the layers written.
    """
    import gguf

    written = [layer for layer in layers if layer >= 1]
    if not written:
        raise VectorError("llama.cpp cannot steer the output of block 0; choose layers >= 1")
    writer = gguf.GGUFWriter(str(path), "controlvector")
    writer.add_string("controlvector.model_hint", model_hint)
    writer.add_uint32("controlvector.layer_count", len(written))
    for layer in written:
        data = (vector.directions[layer].double() * float(scales[layer])).float().numpy()
        writer.add_tensor(f"direction.{layer}", np.ascontiguousarray(data, dtype=np.float32))
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()
    return written
