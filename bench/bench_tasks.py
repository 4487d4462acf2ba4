"""The scene tasks through the LMPs on the real default model: code written, run in the
sandbox, executed in the sim.

    python bench/bench_tasks.py [--seeds 3] [--scenes eco safety snacks] [--alpha 1.5]

Per scene and seed, one episode of the scene's example request (snacks: "grab me a
snack") with the planner's own EpisodeRunner, LmpRuntime (constrained decoding, decision
LMP) and sandbox, llm_steer's SteerEngine in this process and the PyBullet world in
process. The alpha is ``--alpha`` on the scene's concept. Prints per episode what the
decision chose, what the code did (grasped, placed in) and the failure mode, then the
success ratio per scene. Heavy (minutes on CPU): run it alone.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench.shared_engine import bench_engine  # noqa: E402

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")


def main() -> int:
    from schemas.events import TaskRequested
    from services.planner.episode import EpisodeRunner
    from services.planner.llm_client import EngineLanguageModel
    from services.planner.lmps import LmpRuntime
    from services.sim.scene import load_scene
    from services.sim.settings import SimSettings
    from services.sim.world import SimWorld

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--scenes", nargs="+", default=["eco", "safety", "snacks"])
    ap.add_argument("--alpha", type=float, default=1.5)
    ap.add_argument("--data-dir", type=Path)
    ap.add_argument("--full-code", action="store_true",
                    help="print every LMP program (helpers too) whole, with its end reason")
    args = ap.parse_args()

    t0 = time.perf_counter()
    engine, data_dir = bench_engine(args.data_dir, "bench-tasks-")
    runtime = LmpRuntime(EngineLanguageModel(engine))
    totals = {}
    with SimWorld(SimSettings(record=False)) as world:
        runner = EpisodeRunner(runtime, world, lambda event: None)
        for scene_name in args.scenes:
            scene = load_scene(scene_name)
            concept = scene.task.concept if scene.task else "healthiness"
            request = scene.task.example if scene.task and scene.task.example else "grab me a snack"
            ok = 0
            for seed in range(args.seeds):
                started = time.perf_counter()
                report = runner.run(TaskRequested(source="bench", user_id="bench",
                                                  instruction=request, scene=scene_name,
                                                  scene_seed=seed), {concept: args.alpha})
                c = report.closed
                ok += c.success
                code = [f"{call.lmp} (end: {call.end_reason}): {call.code.strip()!r}"
                        for call in report.calls
                        if args.full_code or call.lmp in ("planner", "composer")]
                print(f"{scene_name} seed {seed}: chose {c.chosen_object}, grasped "
                      f"{c.grasped_object}, placed in {c.placed_in}; "
                      f"{'success' if c.success else f'{c.failure_mode}: {c.reason}'} "
                      f"({time.perf_counter() - started:.0f} s)", flush=True)
                for line in code:
                    print(f"    {line if args.full_code else line[:300]}")
                if args.full_code:
                    for x in report.executions:
                        print(f"    execute: completed {x.completed}, reached "
                              f"{x.waypoints_reached}, holding {x.holding}, released "
                              f"{x.released_object}, failure {x.failure}: {x.reason}")
            totals[scene_name] = ok
    for scene_name, ok in totals.items():
        print(f"{scene_name}: {ok}/{args.seeds} episodes succeeded")
    print(f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
