"""Saved programs: a planner started again answers a repeated LMP call from disk, and
only when the same model and decoder would write it (fast tests with a stand-in model;
the real stack's restart is in tests/planner/test_planner_restart_warm.py)."""
from __future__ import annotations

import json

from schemas.llm import Steering
from services.planner.llm_client import ScriptedLanguageModel
from services.planner.lmps import LmpRuntime
from services.planner.program_store import ProgramStore

OBJECTS = ["chocolate", "apple", "granola", "pasta"]


class NamedModel(ScriptedLanguageModel):
    """A stand-in that says which model it is, and counts its generate calls."""

    def __init__(self, code: str, name: str = "m@1|int4"):
        super().__init__(lambda prompt, request: code)
        self.name: str | None = name
        self.calls = 0

    def identity(self):
        return self.name

    def generate(self, request):
        self.calls += 1
        return super().generate(request)


def runtime(model, tmp_path) -> LmpRuntime:
    rt = LmpRuntime(model, store=ProgramStore(tmp_path / "lmp_cache"))
    rt.refresh_identity()
    return rt


def test_a_new_runtime_answers_a_repeated_call_from_disk(tmp_path):
    first_model = NamedModel("ret_val = detect('apple')\n# done")
    first = runtime(first_model, tmp_path).code("parse_query_obj", "the fruit", OBJECTS,
                                                Steering())
    assert first_model.calls >= 1 and not first.from_cache

    # a planner started again (a new runtime on the same folder), same model and decoder
    again_model = NamedModel("something else entirely")
    again = runtime(again_model, tmp_path).code("parse_query_obj", "the fruit", OBJECTS,
                                                Steering())
    assert again.from_cache and again.code == first.code == "ret_val = detect('apple')\n"
    assert again_model.calls == 0

    # another query, scene or LMP is another key
    other = runtime(again_model, tmp_path).code("parse_query_obj", "the snack", OBJECTS,
                                                Steering())
    assert not other.from_cache and again_model.calls >= 1


def test_another_model_or_decoder_never_gets_an_old_program(tmp_path):
    runtime(NamedModel("ret_val = detect('apple')\n# done", "m@1|int4"), tmp_path).code(
        "parse_query_obj", "the fruit", OBJECTS, Steering())
    for name in ("m@2|int4", "m@1|float32"):
        model = NamedModel("ret_val = detect('pasta')\n# done", name)
        call = runtime(model, tmp_path).code("parse_query_obj", "the fruit", OBJECTS,
                                             Steering())
        assert not call.from_cache and call.code == "ret_val = detect('pasta')\n", name
        assert model.calls >= 1


def test_unknown_identity_and_steered_calls_stay_in_memory(tmp_path):
    store_dir = tmp_path / "lmp_cache"
    unknown = NamedModel("ret_val = detect('apple')\n# done", name=None)
    runtime(unknown, tmp_path).code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert len(ProgramStore(store_dir)) == 0          # nothing said which model wrote it

    steered = NamedModel("ret_val = detect('apple')\n# done")
    rt = runtime(steered, tmp_path)
    rt.code("parse_query_obj", "the fruit", OBJECTS, Steering(alpha={"healthiness": 1.0}))
    assert len(ProgramStore(store_dir)) == 0          # it depends on the vector as well
    again = rt.code("parse_query_obj", "the fruit", OBJECTS, Steering(alpha={"healthiness": 1.0}))
    assert again.from_cache                           # memory still answers it

    # the scripted stand-in of other tests never says who it is: never saved
    plain = LmpRuntime(ScriptedLanguageModel(lambda p, r: "ret_val = detect('apple')\n"),
                       store=ProgramStore(store_dir))
    plain.refresh_identity()
    plain.code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert len(ProgramStore(store_dir)) == 0


def test_lmp_cache_off_turns_the_store_off_too(tmp_path):
    model = NamedModel("ret_val = detect('apple')\n# done")
    rt = LmpRuntime(model, lmp_cache=False, store=ProgramStore(tmp_path / "lmp_cache"))
    rt.refresh_identity()
    rt.code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert rt.store is None and not (tmp_path / "lmp_cache").exists()


def test_damaged_or_foreign_files_are_misses(tmp_path):
    store = ProgramStore(tmp_path / "s")
    key = ("parse_query_obj", "prefix", "the fruit", tuple(OBJECTS), None, (), "{}")
    store.put("m|d", key, code="x = 1\n")
    assert store.get("m|d", key)["code"] == "x = 1\n"
    (path,) = (tmp_path / "s").glob("*.json")
    path.write_text("{not json")
    assert store.get("m|d", key) is None
    # a file whose recorded key is another's (a hash collision, a hand edit) is not used
    path.write_text(json.dumps({"key": "other", "code": "y = 2\n"}))
    assert store.get("m|d", key) is None
    # no temporary files are left behind by writes
    store.put("m|d", key, code="x = 1\n")
    assert sorted(p.suffix for p in (tmp_path / "s").iterdir()) == [".json"]


def test_the_store_prunes_its_oldest_files(tmp_path):
    store = ProgramStore(tmp_path / "s", max_entries=20)
    for i in range(30):
        store.put("m|d", ("lmp", str(i)), code=f"x = {i}\n")
    assert store.prune() == 12          # down to 18: 20 less a tenth of 20
    assert len(store) == 18
    assert store.get("m|d", ("lmp", "29")) is not None


def test_a_planner_whose_decoding_changed_never_gets_an_old_program(tmp_path, monkeypatch):
    import services.planner.lmps as lmps

    runtime(NamedModel("ret_val = detect('apple')\n# done"), tmp_path).code(
        "parse_query_obj", "the fruit", OBJECTS, Steering())
    # what a release that edits lmps.py, decoding.py or code_check.py looks like
    monkeypatch.setattr(lmps, "PROGRAM_LOGIC_ID", "another-release")
    model = NamedModel("ret_val = detect('pasta')\n# done")
    call = runtime(model, tmp_path).code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert not call.from_cache and model.calls >= 1


def test_a_model_swap_under_a_running_planner_empties_its_memory_too(tmp_path):
    model = NamedModel("ret_val = detect('apple')\n# done", "m@1|int4")
    rt = LmpRuntime(model)                       # no store: memory only
    rt.refresh_identity()
    rt.code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert rt.code("parse_query_obj", "the fruit", OBJECTS, Steering()).from_cache
    rt.refresh_identity()                        # the same model: the memory stays
    assert rt.code("parse_query_obj", "the fruit", OBJECTS, Steering()).from_cache
    model.name = None                            # llm_steer did not answer: nothing known
    rt.refresh_identity()
    assert rt.code("parse_query_obj", "the fruit", OBJECTS, Steering()).from_cache
    # llm_steer restarted with another model: its own programs, not the old ones
    model.name, model.complete = "m@2|int4", (lambda prompt, request: "ret_val = detect('pasta')\n")
    rt.refresh_identity()
    call = rt.code("parse_query_obj", "the fruit", OBJECTS, Steering())
    assert not call.from_cache and call.code == "ret_val = detect('pasta')\n"
