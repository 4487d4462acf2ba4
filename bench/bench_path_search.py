"""The planner's path search on real scenes: the cost map over the whole grid (as it was)
against the obstacles' support box and the target's separable distance
(services/planner/path_planning.py, ``gaussian_on_support``, ``distance_to_target``).

    python bench/bench_path_search.py [--seeds 5] [--repeats 3]

For each scene (snacks, safety, eco) and seed, the sim (in process, no recording) resets
and observes every object with its occupancy, as an episode's planner does; then each
object in turn is the target and ``plan()`` runs from the gripper to it with the other
objects as obstacles, once with scipy's smoothing, dilation and distance transform of the
whole grid (how it was done before) and once as now, in turn, ``--repeats`` times. Prints the median
milliseconds a plan and their ratio, and checks that both give the same path, cost map
and expansions (exit 1 when not).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from scipy import ndimage
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.planner import path_planning as pp  # noqa: E402
from services.planner.value_maps import GRID, Workspace, empty_map  # noqa: E402
from services.sim.settings import SimSettings  # noqa: E402
from services.sim.world import SimWorld  # noqa: E402
from steerposer.cli_args import between  # noqa: E402

SCENES = ("snacks", "safety", "eco")


def _whole_grid_gaussian(values, sigma):
    return ndimage.gaussian_filter(values, sigma=sigma)


def _whole_grid_distance(target):
    return ndimage.distance_transform_edt(~target).astype(np.float32)


def _whole_grid_obstacles(occupancy, dilation):
    mask = occupancy.astype(bool)
    if dilation > 0 and mask.any():
        mask = ndimage.binary_dilation(mask, iterations=dilation)
    return mask


@contextmanager
def whole_grid():
    """plan() as it was: scipy over every voxel of the grid."""
    saved = pp.gaussian_on_support, pp.obstacle_mask, pp.distance_to_target
    pp.gaussian_on_support, pp.obstacle_mask, pp.distance_to_target = (
        _whole_grid_gaussian, _whole_grid_obstacles, _whole_grid_distance)
    try:
        yield
    finally:
        pp.gaussian_on_support, pp.obstacle_mask, pp.distance_to_target = saved


def problems(seeds: int):
    """(start voxel, maps, obstacles) of every object as the target, per scene and seed."""
    out = []
    with SimWorld(SimSettings(record=False)) as world:
        for scene in SCENES:
            for seed in range(seeds):
                reply = world.reset(seed, scene=scene)
                names = [o.name for o in reply.objects]
                obs = world.observe(names, max_points=0, include_occupancy=True)
                ws = Workspace(obs.workspace.bounds_min, obs.workspace.bounds_max)
                grids = {}
                for o in obs.objects:
                    grid = np.zeros((GRID,) * 3, dtype=bool)
                    if o.occupancy:
                        idx = np.asarray(o.occupancy, dtype=int)
                        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
                    grids[o.name] = (grid, ws.to_voxel(o.position))
                start = ws.to_voxel(obs.gripper.position)
                for target, (_, voxel) in grids.items():
                    affordance = empty_map("affordance")
                    i, j, k = (int(np.clip(round(float(c)), 0, GRID - 1)) for c in voxel)
                    affordance[i, j, k] = 1.0
                    keep_clear = np.zeros((GRID,) * 3, dtype=bool)
                    for name, (grid, _) in grids.items():
                        if name != target:
                            keep_clear |= grid
                    out.append((f"{scene}/{seed}/{target}", start,
                                {"affordance": affordance}, keep_clear))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=between(1, kind=int), default=5, help="scene seeds per scene")
    ap.add_argument("--repeats", type=between(1, kind=int), default=3, help="rounds over every plan")
    args = ap.parse_args(argv)
    cases = problems(args.seeds)
    times: dict[str, list[float]] = {"whole grid": [], "boxes": []}
    mismatches = []
    for _ in tqdm(range(args.repeats), desc="repeats", unit="round"):
        for label, start, maps, keep_clear in cases:
            results = {}
            for side in times:   # in turn, so the machine's load falls on both
                if side == "whole grid":
                    with whole_grid():
                        t = time.perf_counter()
                        results[side] = pp.plan(start, maps, keep_clear)
                else:
                    t = time.perf_counter()
                    results[side] = pp.plan(start, maps, keep_clear)
                times[side].append(time.perf_counter() - t)
            a, b = results["whole grid"], results["boxes"]
            if not (np.array_equal(a.path_voxels, b.path_voxels)
                    and np.array_equal(a.cost_map, b.cost_map)
                    and a.expansions == b.expansions):
                mismatches.append(label)
    ms = {side: 1000 * statistics.median(v) for side, v in times.items()}
    print(f"{len(cases)} plans ({', '.join(SCENES)}; {args.seeds} seeds; every object the "
          f"target) x {args.repeats} repeats\n")
    print("| cost map | ms a plan (median) | ratio to the whole grid |")
    print("|---|---|---|")
    for side, value in ms.items():
        print(f"| {side} | {value:.1f} | {value / ms['whole grid']:.2f} |")
    same = "every path, cost map and expansion count the same" if not mismatches else \
        f"DIFFERENT results in {len(mismatches)} plans: {mismatches[:5]}"
    print(f"\n{same}")
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
