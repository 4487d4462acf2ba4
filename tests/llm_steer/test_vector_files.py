"""Vector files on disk: round trip, tamper detection, llama.cpp export."""
import json

import numpy as np
import pytest
import torch

from services.llm_steer.vectors import (
    VectorError,
    export_control_vector,
    load_all,
    load_vector,
    save_vector,
    vector_paths,
)


def test_round_trip_and_sidecar(engine, tmp_path):
    v = engine.vectors["healthiness"]
    save_vector(v, tmp_path)
    back = load_vector(tmp_path / "healthiness.safetensors")
    assert back.vector_id == v.vector_id
    assert torch.equal(back.directions, v.directions) and torch.equal(back.second, v.second)
    meta = json.loads((tmp_path / "healthiness.json").read_text())
    for key in ("model_id", "method", "token_position", "dataset_hash", "explained_variance",
                "layer_convention", "n_pairs"):
        assert key in meta


def test_tampered_tensors_are_refused(engine, tmp_path):
    v = engine.vectors["healthiness"]
    save_vector(v, tmp_path)
    meta_path = vector_paths(tmp_path, "healthiness")[1]
    meta = json.loads(meta_path.read_text())
    meta["vector_id"] = "healthiness-0000000000000000"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(VectorError, match="does not match"):
        load_vector(tmp_path / "healthiness.safetensors")
    vectors, errors = load_all(tmp_path)
    assert "healthiness" not in vectors and "healthiness" in errors


def test_llama_cpp_control_vector_export(engine, tmp_path):
    import gguf
    v = engine.vectors["healthiness"]
    path = tmp_path / "healthiness.gguf"
    layers = [0] + engine.layers
    written = export_control_vector(v, path, engine.scales, layers)
    assert written == engine.layers                       # block 0 has no llama.cpp slot
    reader = gguf.GGUFReader(str(path))
    arch = reader.fields["general.architecture"]
    assert bytes(arch.parts[arch.data[0]]).decode() == "controlvector"
    names = {t.name: t for t in reader.tensors}
    assert set(names) == {f"direction.{layer}" for layer in engine.layers}
    for layer in engine.layers:
        data = np.asarray(names[f"direction.{layer}"].data, dtype=np.float32)
        expected = (v.directions[layer] * engine.scales[layer]).numpy()
        assert np.allclose(data, expected, atol=1e-5)
