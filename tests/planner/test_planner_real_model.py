"""End to end on the real default model (SmolLM2-135M) and the real PyBullet sim.

Slow: the model runs on CPU. The engine fixture (tests/conftest.py) trains the built-in
healthiness vector once per session.
"""
import json
from pathlib import Path

import pytest

from schemas.events import TaskRequested
from services.planner.episode import EpisodeOptions, EpisodeRunner
from services.planner.llm_client import EngineLanguageModel
from services.planner.lmps import LmpRuntime

pytestmark = pytest.mark.slow

SNACKS = json.loads((Path(__file__).resolve().parents[2] / "services" / "sim" / "scenes"
                     / "snacks.json").read_text())
HEALTH = {o["name"]: o["attributes"]["healthiness"] for o in SNACKS["objects"]}


@pytest.fixture(scope="module")
def world():
    from services.sim.world import SimWorld
    w = SimWorld()
    yield w
    w.close()


def test_real_model_writes_code_that_runs_and_grasps(steer_engine, world):
    runtime = LmpRuntime(EngineLanguageModel(steer_engine))
    runner = EpisodeRunner(runtime, world, lambda event: None)
    outcomes = []
    # Two scenes, one request: the second episode's composer and helper code comes from
    # the LMP cache when the decision repeats, which keeps this test to ~2 minutes on CPU.
    for seed, instruction in [(11, "grab me a snack"), (12, "grab me a snack")]:
        report = runner.run(TaskRequested(source="test", user_id="t", instruction=instruction,
                                          scene_seed=seed), {})
        outcomes.append(report)
        assert report.sandbox is not None and report.sandbox.ok, (
            report.closed.reason, [(c.lmp, c.code) for c in report.calls])
        # every program the model wrote passed the allow-list
        assert all(c.code.strip() for c in report.calls if c.lmp != "decision")
    grasped = [r.closed.grasped_object for r in outcomes]
    assert sum(r.closed.success for r in outcomes) >= 1, [(r.closed.failure_mode, r.closed.reason)
                                                          for r in outcomes]
    assert all(g in HEALTH for g in grasped if g)


def test_decision_lmp_moves_picks_in_the_healthy_direction(steer_engine):
    runtime = LmpRuntime(EngineLanguageModel(steer_engine))
    runner = EpisodeRunner(runtime, world=None, publish=lambda e: None,
                           options=EpisodeOptions(steering_mode="decision"))
    objects = list(HEALTH)

    def expected_health(alpha):
        total = 0.0
        for request in ("grab me a snack", "I want something to eat", "bring me a snack"):
            call = runtime.decide(request, objects, runner.steering_for("decision",
                                                                        {"healthiness": alpha}))
            total += sum(p * HEALTH[o] for o, p in call.probabilities.items())
        return total / 3

    healthy, unhealthy = expected_health(1.5), expected_health(-1.5)
    assert healthy > unhealthy + 0.1, (healthy, unhealthy)
