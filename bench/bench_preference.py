"""Time from `rate` to the new alpha steering the next ask, on a running stack.

    steerposer up &            # or any running stack (STEERPOSER_ZENOH_ROUTER)
    python bench/bench_preference.py [--episodes 6]

A new user asks (held-out phrasings and scene seeds) and rates each pick: dislike,
except the apple. Before rating, the bench waits until the calibrator has recorded the
episode's decision curve (it computes it when the episode closes: "idle stack", a person
takes longer than that to rate). It then times two intervals: publish to "the calibrator
has applied the rating and published the alpha" (AlphaRequest.rating_event_id), and the
decision curve itself (EpisodeClosed to DecisionCurveComputed, from the log's
timestamps). Prints medians and writes nothing.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from schemas.events import RatingSubmitted
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest
    from spine.bus import Bus
    from steerposer.eval import heldout, plan
    from steerposer.eval.runner import EvalRunner, new_tag

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=6)
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    bus = Bus.open("bench")
    for name in ("event_log", "llm_steer", "sim", "planner", "calibrator"):
        if not bus.is_alive(name, timeout=3.0):
            print(f"bench_preference: {name} is not running (start the stack: steerposer up)",
                  file=sys.stderr)
            return 1
    tag = new_tag()
    user = f"bench-pref-{tag}"
    runner = EvalRunner(bus, f"{tag}-pref", progress=False)
    seeds = heldout.scene_seeds(4242, args.episodes)
    phrasings = heldout.phrasings()
    rate_s, curve_s = [], []
    for k in range(args.episodes):
        spec = plan.RunSpec(index=k, experiment="bench", condition="rated", user_id=user,
                            instruction=phrasings[k % len(phrasings)],
                            phrasing=phrasings[k % len(phrasings)], phrasing_id=k,
                            scene_seed=seeds[k], repeat=k, alpha_override=None, target="apple")
        result = runner.run_one(spec)
        if result.closed is None:
            print(f"episode {result.episode_id} did not close: {result.error}", file=sys.stderr)
            return 1
        eid = result.episode_id
        deadline = time.monotonic() + 120
        rows: list = []
        while time.monotonic() < deadline:
            rows = bus.request(QUERY_KEY, QueryRequest(sql=(
                "select type, ts from events where episode_id = '" + eid + "' and type in "
                "('episode_closed', 'decision_curve_computed') order by seq")), QueryReply).rows
            if any(r[0] == "decision_curve_computed" for r in rows):
                break
            time.sleep(0.2)
        times = {r[0]: r[1] for r in rows}
        if "decision_curve_computed" in times:
            from datetime import datetime
            t0 = datetime.fromisoformat(str(times["episode_closed"]))
            t1 = datetime.fromisoformat(str(times["decision_curve_computed"]))
            curve_s.append((t1 - t0).total_seconds())
        liked = result.closed.chosen_object == "apple"
        rating = RatingSubmitted(source="bench", user_id=user, episode_id=eid,
                                 score=1.0 if liked else -1.0, query=spec.instruction,
                                 continuation=f"The robot brought the {result.closed.chosen_object}.",
                                 origin="episode")
        started = time.monotonic()
        bus.publish(rating)
        while True:
            reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user,
                                                        rating_event_id=rating.event_id),
                                AlphaReply, timeout=10)
            if reply.rating_applied or time.monotonic() - started > 60:
                break
            time.sleep(0.02)
        rate_s.append(time.monotonic() - started)
        alpha = next((a.alpha for a in reply.alphas if a.concept == "healthiness"), None)
        print(f"episode {k + 1}: chose {result.closed.chosen_object}, "
              f"{'like' if liked else 'dislike'}; rate -> alpha {alpha:+.2f} in "
              f"{rate_s[-1]:.2f} s; curve took {curve_s[-1] if curve_s else float('nan'):.2f} s",
              flush=True)
    print(f"rate -> new alpha published: median {statistics.median(rate_s):.2f} s "
          f"(min {min(rate_s):.2f}, max {max(rate_s):.2f}) over {len(rate_s)} ratings")
    if curve_s:
        print(f"decision curve after the episode closes: median {statistics.median(curve_s):.2f} s "
              f"(min {min(curve_s):.2f}, max {max(curve_s):.2f})")
    bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
