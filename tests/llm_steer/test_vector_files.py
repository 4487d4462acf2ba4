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


def _engine_in(data_dir, steer_engine, engine, cache_root, **settings):
    """A second engine on the session's model with its own data dir; its built-in vector
    cache is under ``cache_root`` (the scales stay the session's cached ones)."""
    from services.llm_steer.engine import SteerEngine
    from spine.settings import CommonSettings

    eng = SteerEngine(settings=engine.settings.model_copy(update=settings),
                      common=CommonSettings(data_dir=data_dir), lm=steer_engine.lm)
    eng._model_cache_dir = lambda: cache_root   # type: ignore[method-assign]
    return eng


@pytest.fixture
def small_safety(monkeypatch):
    """The built-in safety dataset cut to its first 6 pairs (a training of a second, not
    of 90 texts): what the cache keeps and finds does not depend on the dataset's size."""
    from services.llm_steer import engine as engine_module

    real = engine_module.builtin_dataset

    def small(concept):
        pairs, _digest, paths = real(concept)
        from services.llm_steer.vectors import pairs_hash

        return pairs[:6], pairs_hash(pairs[:6]), paths

    monkeypatch.setattr(engine_module, "builtin_dataset", small)
    return small


def test_a_new_data_dir_takes_the_builtin_vector_from_the_cache(engine, steer_engine, tmp_path,
                                                                 monkeypatch, small_safety):
    from services.llm_steer import engine as engine_module

    builtin_dataset = small_safety
    cache = tmp_path / "model-stats"
    first = _engine_in(tmp_path / "a", steer_engine, engine, cache)
    trained = first.train_builtin(["safety"], progress=False)[0]
    digest = builtin_dataset("safety")[1]
    cached = first.builtin_cache_path("safety", digest)
    assert cached is not None and cached.is_file() and cached.parent == cache / "vectors"

    # another data dir: the same vector, and no training
    def no_training(*a, **kw):
        raise AssertionError("trained although the cache has the vector")

    monkeypatch.setattr(engine_module, "train_vector", no_training)
    second = _engine_in(tmp_path / "b", steer_engine, engine, cache)
    assert "safety" in second.missing_builtin_concepts()
    got = second.train_builtin(["safety"], progress=False)[0]
    assert got.vector_id == trained.vector_id
    assert torch.equal(got.directions, trained.directions)
    assert second.vectors["safety"].vector_id == trained.vector_id
    assert "safety" not in second.missing_builtin_concepts()
    # it is the data dir's own now: a restart loads it from there
    assert load_vector(tmp_path / "b" / "vectors" / "safety.safetensors").vector_id == \
        trained.vector_id

    # what decides the numbers is in the key: another dataset, batch or position misses
    assert first.builtin_cache_path("safety", "0" * 64) != cached
    settings = first.settings
    for other in ({"extraction_batch_size": 8}, {"builtin_token_position": "last"},
                  {"dtype": "bfloat16"}):
        first.settings = settings.model_copy(update=other)
        assert first.builtin_cache_path("safety", digest) not in (cached, None), other
    # off: no cache at all
    first.settings = settings.model_copy(update={"vector_cache": False})
    assert first.builtin_cache_path("safety", digest) is None
    first.settings = settings
    # cached=False (an explicit retrain) trains
    with pytest.raises(AssertionError, match="trained although"):
        second.train_builtin(["safety"], progress=False, cached=False)


def test_a_torn_cache_file_is_trained_over(engine, steer_engine, tmp_path, small_safety):
    builtin_dataset = small_safety
    cache = tmp_path / "model-stats"
    eng = _engine_in(tmp_path / "a", steer_engine, engine, cache)
    path = eng.builtin_cache_path("safety", builtin_dataset("safety")[1])
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a safetensors file")
    path.with_suffix(".json").write_text("{}")
    vector = eng.train_builtin(["safety"], progress=False)[0]
    assert eng.vectors["safety"].vector_id == vector.vector_id
    assert load_vector(path).vector_id == vector.vector_id     # replaced by the new one
