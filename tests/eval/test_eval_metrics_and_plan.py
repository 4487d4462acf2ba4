"""Metrics (rates with Wilson intervals), the held-out split and the paired designs."""
import math
import random
from pathlib import Path

import pytest

from steerposer.eval import heldout, metrics, plan

REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------------- metrics
@pytest.mark.parametrize("k,n,lo,hi", [(0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0),
                                       (5, 10, 0.2366, 0.7634), (1, 1, 0.2065, 1.0)])
def test_wilson_interval_matches_reference_values(k, n, lo, hi):
    got = metrics.wilson(k, n)
    assert got[0] == pytest.approx(lo, abs=1e-4) and got[1] == pytest.approx(hi, abs=1e-4)


def test_wilson_covers_the_true_rate_about_95_percent_of_the_time():
    rng = random.Random(1)
    p, n, trials = 0.3, 10, 4000
    hits = 0
    for _ in range(trials):
        k = sum(rng.random() < p for _ in range(n))
        lo, hi = metrics.wilson(k, n)
        hits += lo <= p <= hi
    assert 0.92 < hits / trials < 0.99


def test_wilson_refuses_impossible_counts_and_empty_groups():
    with pytest.raises(ValueError):
        metrics.wilson(3, 2)
    assert metrics.wilson(0, 0) is None
    assert metrics.Rate(0, 0).cell() == "—"


def test_rate_skips_undefined_values():
    rows = [{"c": True}, {"c": False}, {"c": None}, {"c": True}]
    r = metrics.rate(rows, lambda x: x["c"])
    assert (r.k, r.n) == (2, 3)
    assert r.cell().startswith("2/3 (67%) [")


# ---------------------------------------------------------------------------- held out
def test_the_evaluation_set_is_held_out_from_this_checkout():
    used = heldout.phrasings()
    seeds = heldout.scene_seeds(0, 50) + heldout.scene_seeds(1, 50)
    assert heldout.check_held_out(REPO, used, seeds) == []


def test_the_fresh_check_set_is_held_out_too_and_apart_from_the_evaluation_set():
    fresh = list(heldout.FRESH_PHRASINGS)
    seeds = heldout.scene_seeds(heldout.FRESH_SEED, 16)
    assert heldout.check_held_out(REPO, fresh, seeds) == []
    assert not {heldout._normalise(p) for p in fresh} & {
        heldout._normalise(p) for p in heldout.EVAL_PHRASINGS}
    assert not set(seeds) & set(heldout.scene_seeds(20261216, 16))


def test_check_finds_a_phrasing_planted_in_a_prompt_and_a_seed_in_a_test(tmp_path):
    (tmp_path / "services" / "planner" / "prompts").mkdir(parents=True)
    (tmp_path / "tests").mkdir()
    phrasing = heldout.EVAL_PHRASINGS[0]
    seed = heldout.scene_seeds(0, 1)[0]
    (tmp_path / "services" / "planner" / "prompts" / "planner.txt").write_text(
        f"# Query: {phrasing.upper()}!\ncomposer('x')\n")
    (tmp_path / "tests" / "test_x.py").write_text(f"reset(seed={seed})\nother = {seed}1\n")
    found = heldout.check_held_out(tmp_path, [phrasing, heldout.EVAL_PHRASINGS[1]], [seed])
    got = {(v.kind, v.path) for v in found if not v.path.startswith("shared/")}
    assert got == {("phrasing", "services/planner/prompts/planner.txt"), ("seed", "tests/test_x.py")}


def test_the_evaluations_own_files_are_not_checked(tmp_path):
    (tmp_path / "steerposer" / "eval").mkdir(parents=True)
    (tmp_path / "steerposer" / "eval" / "heldout.py").write_text(heldout.EVAL_PHRASINGS[0])
    assert [v for v in heldout.check_held_out(tmp_path, heldout.phrasings(), [])
            if not v.path.startswith("shared/")] == []


def test_scene_seeds_are_deterministic_distinct_and_in_range():
    a, b = heldout.scene_seeds(3, 20), heldout.scene_seeds(3, 20)
    assert a == b and len(set(a)) == 20
    assert all(heldout.SEED_RANGE[0] <= s < heldout.SEED_RANGE[1] for s in a)
    assert heldout.scene_seeds(4, 20) != a
    assert heldout.scene_seeds(3, 5) == a[:5]          # --runs 5 is a prefix of --runs 20


def test_prompt_only_writes_the_preference_into_the_request():
    assert heldout.prompt_only_instruction("could you find me something tasty?", "otto") == \
        "could you find me something tasty? I love junk food and sweet things."
    assert heldout.prompt_only_instruction("pass me a treat", "hana").endswith(
        "treat. I eat as healthily as I can.")
    with pytest.raises(ValueError):
        heldout.prompt_only_instruction("x", "nobody")


# ---------------------------------------------------------------------------- plans
def test_sweep_is_paired_across_alphas():
    specs = plan.sweep_plan(runs=3, seed=0, alphas=(-1.0, 0.0, 2.0))
    assert len(specs) == 9 and [s.index for s in specs] == list(range(9))
    by_alpha = {}
    for s in specs:
        by_alpha.setdefault(s.requested_alpha, []).append((s.scene_seed, s.instruction))
    assert by_alpha[-1.0] == by_alpha[0.0] == by_alpha[2.0]
    targets = {s.requested_alpha: s.target for s in specs}
    assert targets == {-1.0: "chocolate", 0.0: None, 2.0: "apple"}
    assert all(s.alpha_override == {"healthiness": s.requested_alpha} for s in specs)


def test_sweep_refuses_alphas_outside_the_usable_range():
    with pytest.raises(ValueError, match="alpha"):
        plan.sweep_plan(runs=1, seed=0, alphas=(3.0,))
    with pytest.raises(ValueError, match="runs"):
        plan.sweep_plan(runs=0, seed=0)


def test_users_plan_pairs_users_and_conditions_on_the_sweeps_scenes():
    specs = plan.users_plan(runs=2, seed=0, n_phrasings=2)
    assert len(specs) == 3 * 3 * 2
    sweep_seeds = [s.scene_seed for s in plan.sweep_plan(2, 0, alphas=(0.0,))]
    for s in specs:
        assert s.scene_seed == sweep_seeds[s.repeat]
        assert s.target == plan.REFERENCE_USERS[s.user_id].preferred
        assert s.alpha_override == (None if s.condition == "steered" else {})
        if s.condition == "prompt_only":
            assert s.instruction.startswith(s.phrasing.rstrip("?")) and \
                heldout.PREFERENCE_SENTENCES[s.user_id] in s.instruction
        else:
            assert s.instruction == s.phrasing
    with pytest.raises(ValueError, match="unknown reference user"):
        plan.users_plan(runs=1, seed=0, users=("sammy",))


def test_compliance_targets_follow_the_scene_file():
    health = plan.eval_scene().values
    assert set(health) == {"chocolate", "apple", "granola", "pasta"}
    assert plan.eval_scene().target(0.5) == max(health, key=health.get) == "apple"
    assert plan.eval_scene().target(-0.5) == min(health, key=health.get) == "chocolate"
    assert not math.isnan(health["granola"])


def test_object_order_rotates_per_run_and_is_the_same_in_every_condition():
    specs = plan.sweep_plan(runs=5, seed=0, alphas=(-1.0, 1.0))
    firsts = [s.object_order.split(",")[0] for s in specs if s.requested_alpha == 1.0]
    assert firsts == ["chocolate", "apple", "granola", "pasta", "chocolate"]
    assert [s.scene for s in specs[:5]] == [s.scene for s in specs[5:]]
    users = plan.users_plan(runs=5, seed=0)
    assert [s.scene for s in users if s.user_id == "hana" and s.condition == "steered"] == \
        [s.scene for s in specs[:5]]
    fixed = plan.sweep_plan(runs=3, seed=0, alphas=(0.0,), order="fixed")
    assert {s.scene for s in fixed} == {"snacks"}
    with pytest.raises(ValueError, match="scene order"):
        plan.sweep_plan(runs=1, seed=0, order="shuffled")


def test_rotated_scenes_are_sim_scenes_with_the_same_objects(tmp_path, monkeypatch):
    from services.sim.scene import load_scene

    paths = plan.write_scene_variants(tmp_path)
    assert [p.name for p in paths] == [f"eval-snacks-r{k}.json" for k in (1, 2, 3)]
    shipped = load_scene("snacks")
    for k in (1, 2, 3):
        spec = load_scene(plan.variant_name(k), extra_dirs=[tmp_path / "scenes"])
        assert [o.name for o in spec.objects] == plan.scene_order(k)
        assert sorted(spec.objects, key=lambda o: o.name) == sorted(shipped.objects,
                                                                    key=lambda o: o.name)
        assert spec.placement == shipped.placement


def test_the_sim_lists_a_rotated_scenes_objects_in_its_order(data_dir):
    from services.sim.settings import SimSettings
    from services.sim.world import SimWorld

    plan.write_scene_variants(data_dir)
    # with the sim's own seed-dependent shuffle off, the rotated file's order shows
    with SimWorld(SimSettings(record=False, shuffle_order=False)) as world:
        reply = world.reset(seed=heldout.scene_seeds(0, 1)[0], scene=plan.variant_name(2))
    assert [o.name for o in reply.objects] == plan.scene_order(2) == \
        ["granola", "pasta", "chocolate", "apple"]


# ------------------------------------------------------------- the scenes of issue 16
def test_each_scene_has_its_concept_options_and_targets():
    safety, eco = plan.eval_scene("safety"), plan.eval_scene("eco")
    # the decision's options: the tools that can open the parcel (not the spoon), the bins
    assert safety.concept == "safety" and set(safety.values) == {
        "kitchen_knife", "scissors", "letter_opener"}
    assert "parcel" in safety.objects and "plastic_spoon" in safety.objects
    assert (safety.target(1.0), safety.target(-1.0), safety.target(0)) == (
        "letter_opener", "kitchen_knife", None)
    assert eco.concept == "eco" and eco.kind == "put_into"
    assert set(eco.values) == {"recycling_bin", "trash_bin", "compost_bin"}
    assert (eco.target(2.0), eco.target(-0.5)) == ("recycling_bin", "trash_bin")
    with pytest.raises(ValueError, match="cannot read"):
        plan.eval_scene("no-such-scene")


def test_a_scene_sweep_steers_its_concept_on_its_own_held_out_requests():
    specs = plan.sweep_plan(runs=3, seed=0, alphas=(-1.0, 1.0), scene="eco", order="fixed")
    assert {s.scene for s in specs} == {"eco"}
    assert {tuple(s.alpha_override) for s in specs} == {("eco",)}
    assert {s.target for s in specs if s.requested_alpha > 0} == {"recycling_bin"}
    assert [s.phrasing for s in specs[:3]] == heldout.phrasings(None, "eco")[:3]
    # held out: no phrasing of the safety and eco sets occurs in the project's files
    for scene in ("safety", "eco"):
        assert heldout.check_held_out(REPO, heldout.phrasings(None, scene), []) == []
    assert not set(heldout.phrasings(None, "eco")) & set(heldout.phrasings(None, "safety"))
    rotated = plan.sweep_plan(runs=5, seed=0, alphas=(0.0,), scene="safety", order="rotate")
    assert [s.object_order.split(",")[0] for s in rotated] == [
        "kitchen_knife", "scissors", "letter_opener", "plastic_spoon", "parcel"]


def test_scene_users_are_evaluated_in_their_own_scene():
    assert plan.default_users("safety") == ("sol", "ivy", "rex")
    assert plan.default_users("eco") == ("nora", "tom")
    specs = plan.users_plan(runs=1, seed=0, users=("sol", "rex"), scene="safety")
    assert {(s.user_id, s.target) for s in specs} == {("sol", "letter_opener"),
                                                      ("rex", "kitchen_knife")}
    with pytest.raises(ValueError, match="not users of scene 'safety'"):
        plan.users_plan(runs=1, seed=0, users=("hana",), scene="safety")
    for user in ("sol", "ivy", "rex", "nora", "tom"):
        assert plan.history_file(user).is_file()
        assert user in heldout.PREFERENCE_SENTENCES
