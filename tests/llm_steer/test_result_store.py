"""Results kept on disk (services/llm_steer/result_store.py): the file on its own, and
the real model's choose rows and projections taken from it by a later engine instead of
computed again."""
from __future__ import annotations

import logging
import sqlite3

import pytest

from schemas.llm import Steering
from services.llm_steer import result_store as cs
from services.llm_steer.result_store import ResultStore

H = "healthiness"


def test_a_row_is_found_under_its_key_and_identity_only(tmp_path):
    path = tmp_path / "choices.sqlite3"
    first = ResultStore(path, identity="model-a")
    first.put_many([(("frame", "prompt", (" apple", " pasta"), 1.5), {"apple": 0.7}),
                    (("frame", "prompt", (" apple", " pasta"), -1.5), {"apple": 0.2})])
    # another process on the same file
    again = ResultStore(path, identity="model-a")
    got = again.get_many([("frame", "prompt", (" apple", " pasta"), 1.5),
                          ("frame", "prompt", (" apple", " pasta"), 0.5),
                          ("frame", "prompt", (" apple", " pasta"), -1.5)])
    assert got == [{"apple": 0.7}, None, {"apple": 0.2}]
    assert (again.hits, again.misses) == (2, 1)
    # the same key computed by another model (or code, or scales) is not this row
    other = ResultStore(path, identity="model-b")
    assert other.get_many([("frame", "prompt", (" apple", " pasta"), 1.5)]) == [None]
    assert len(again) == 2


def test_a_damaged_row_is_a_miss_and_an_unusable_file_costs_no_error(tmp_path, caplog):
    path = tmp_path / "choices.sqlite3"
    store = ResultStore(path, identity="m")
    store.put_many([(("k",), {"x": 1})])
    with sqlite3.connect(path) as db:
        db.execute("UPDATE results SET result = '{not json'")
    assert ResultStore(path, identity="m").get_many([("k",)]) == [None]

    # a path that cannot be a database: a warning once, then every call is a plain miss
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    broken = ResultStore(blocker / "choices.sqlite3", identity="m")
    with caplog.at_level(logging.WARNING, logger="steerposer.llm_steer.result_store"):
        broken.put_many([(("k",), {"x": 1})])
        assert broken.get_many([("k",)]) == [None]
        broken.put_many([(("k",), {"x": 1})])
    assert sum("could not" in r.getMessage() for r in caplog.records) == 1


def test_the_file_keeps_at_most_its_rows(tmp_path, monkeypatch):
    monkeypatch.setattr(cs, "_PRUNE_EVERY", 10)
    store = ResultStore(tmp_path / "choices.sqlite3", identity="m", max_rows=20)
    for i in range(50):
        store.put_many([((i,), {"i": i})])
    assert len(store) <= 20
    # the newest rows stay
    assert store.get_many([(49,)]) == [{"i": 49}]
    assert store.get_many([(0,)]) == [None]


def test_a_later_engine_takes_the_real_models_rows_from_the_file(engine, tmp_path,
                                                                 monkeypatch):
    """What a restarted llm_steer (or a new data dir on the same model cache) sees: rows
    computed once are answered from the file with no forward pass, equal to what was
    computed; a row the file lacks, or one of another identity, is computed."""
    prefix = "User: I need a snack for the road.\nThe robot picked up one of the objects ("
    names = [" apple", " chocolate", " granola"]
    prompt = ", ".join(names).strip() + ") and brought the user the"
    rows = [(prompt, names, Steering(alpha={H: a})) for a in (-1.0, 1.0)]
    path = tmp_path / "choices.sqlite3"
    identity = engine._choice_identity()
    monkeypatch.setattr(engine.choice_cache, "store", ResultStore(path, identity))
    engine.choice_cache.clear()
    cache = engine.choice_cache
    made, read = cache.computed, cache.store_hits
    computed = engine.choose_batch(rows, prefix=prefix)
    assert len(ResultStore(path, identity)) == 2
    assert (cache.computed - made, cache.store_hits - read) == (2, 0)   # what status counts

    # a new process: its memory is empty, its store another connection to the file
    engine.choice_cache.clear()
    monkeypatch.setattr(engine.choice_cache, "store", ResultStore(path, identity))
    passes = engine.forward_passes
    made, read = cache.computed, cache.store_hits
    stored = engine.choose_batch(rows, prefix=prefix)
    assert engine.forward_passes == passes
    assert (cache.computed - made, cache.store_hits - read) == (0, 2)
    assert [s.options for s in stored] == [c.options for c in computed]
    assert [s.scores for s in stored] == [c.scores for c in computed]
    assert [s.steered for s in stored] == [c.steered for c in computed] == [True, True]
    assert computed[0].options != computed[1].options     # the rows differ: not one answer

    # a row it has not seen is computed; so is a seen row under another identity
    engine.choose_batch([(prompt, names, Steering(alpha={H: 0.5}))], prefix=prefix)
    assert engine.forward_passes > passes
    engine.choice_cache.clear()
    monkeypatch.setattr(engine.choice_cache, "store",
                        ResultStore(path, identity.replace('"torch"', '"other torch"')))
    passes = engine.forward_passes
    again = engine.choose_batch(rows[:1], prefix=prefix)
    assert engine.forward_passes > passes
    assert again[0].options == pytest.approx(computed[0].options, abs=1e-4)


def test_the_identities_name_what_decides_the_numbers(engine):
    identity = engine._choice_identity()
    for part in (engine.lm.model_id, "float32", '"scales"', '"code"', '"torch"'):
        assert part in identity, part
    projection = engine._projection_identity()
    for part in (engine.lm.model_id, "float32", '"code"', '"torch"'):
        assert part in projection, part
    assert projection != identity


def test_a_later_engine_takes_projections_from_the_file_and_computes_only_new_texts(
        engine, tmp_path, monkeypatch):
    from schemas.llm import ProjectItem
    from services.llm_steer import engine as engine_module

    computed_texts: list[int] = []
    real = engine_module.extract_hidden_at

    def counting(lm, texts, *args, **kwargs):
        computed_texts.append(len(texts))
        return real(lm, texts, *args, **kwargs)

    monkeypatch.setattr(engine_module, "extract_hidden_at", counting)
    path = tmp_path / "projections.sqlite3"
    identity = engine._projection_identity()
    items = [ProjectItem(query="Pick a snack for me.", continuation="I took the apple."),
             ProjectItem(query="Pick a snack for me.", continuation="I took the chocolate.")]
    monkeypatch.setattr(engine, "projection_store", ResultStore(path, identity))
    made, read = engine.projections_computed, engine.projections_from_store
    first = engine.project(items, [H])
    assert computed_texts == [2]
    assert (engine.projections_computed - made, engine.projections_from_store - read) == (2, 0)

    monkeypatch.setattr(engine, "projection_store", ResultStore(path, identity))  # a new process
    again = engine.project(items, [H])
    assert computed_texts == [2]                           # no forward pass
    assert (engine.projections_computed - made, engine.projections_from_store - read) == (2, 2)
    assert again == first
    # the two texts project apart on the concept (not one stored answer for both)
    assert first[0].projections[0].layers[-1].first != first[1].projections[0].layers[-1].first
    # a batch with one new text computes that text only, and gives the same for the old
    new = ProjectItem(query="Pick a snack for me.", continuation="I took the granola.")
    mixed = engine.project([items[1], new], [H])
    assert computed_texts == [2, 1]
    assert mixed[0] == first[1]
    # other layers are another projection
    engine.project(items[:1], [H], layers=[12, 13])
    assert computed_texts == [2, 1, 1]
    # and without a store every call computes
    monkeypatch.setattr(engine, "projection_store", None)
    assert engine.project(items[:1], [H]) == first[:1]
    assert computed_texts == [2, 1, 1, 1]
