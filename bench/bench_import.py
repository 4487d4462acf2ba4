"""A bulk import against the bare forward passes, and the robot while one drains.

    steerposer up &            # or any running stack (STEERPOSER_ZENOH_ROUTER)
    python bench/bench_import.py [--ratings 10000] [--during 2000]

Three measurements in one run, on the same stack:

1. **bare**: llm_steer projects the import's texts for every concept, in requests of
   ``--batch`` texts, one after the other: the forward passes an import cannot avoid.
2. **import**: ``steerposer ratings import`` of the same texts for a new user, until
   the calibrator's alpha counts every rating (``pending`` 0). Nothing else runs.
   Target: import / bare <= 1.5.
3. **during**: a second import of ``--during`` ratings; while it drains, a user rates
   an episode (time to the new alpha, target <= 2 s) and asks twice (against the same
   two asks on the idle stack before it, target <= 1.5x). Each ask is made once first,
   untimed, so idle and busy asks find the same LMP caches: otherwise the comparison
   is between phrasings, not loads. ``--only-during`` skips 1 and 2.

The texts are the paper's junk-healthy pairs (../shared/datasets) when present, else
the project's datasets/users files, made unique by a numbered suffix. Prints a Markdown
table and writes it with the numbers to docs/img/import.{md,json}.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# time the model, not the choose rows an earlier run kept on disk
os.environ.setdefault("STEERPOSER_LLM_RESULT_STORE", "false")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = REPO.parent / "shared" / "datasets" / "steerposer" / "junk-healthy.json"


def source_pairs() -> list[dict]:
    if SHARED.is_file():
        return json.loads(SHARED.read_text())
    out: list[dict] = []
    for f in sorted((REPO / "datasets" / "users").glob("*.json")):
        out.extend(json.loads(f.read_text()))
    return out


def make_pairs(n_pairs: int, tag: str) -> list[dict]:
    base = source_pairs()
    return [{"input": p["input"],
             "compliant_continuation": f'{p["compliant_continuation"]} ({tag} {k})',
             "non_compliant_continuation": f'{p["non_compliant_continuation"]} ({tag} {k})'}
            for k in range(n_pairs) for p in [base[k % len(base)]]]


def wait_absorbed(bus, user: str, n: int, timeout: float, progress: str):
    from rich.progress import Progress

    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from spine.errors import RequestFailed

    deadline = time.monotonic() + timeout
    with Progress(transient=True) as bar:
        task = bar.add_task(progress, total=n)
        while time.monotonic() < deadline:
            try:
                reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user), AlphaReply,
                                    timeout=10)
            except RequestFailed:       # unknown_user until the first rating lands
                time.sleep(0.2)
                continue
            counted = max((a.n_ratings for a in reply.alphas), default=0)
            bar.update(task, completed=counted)
            if reply.pending == 0 and counted >= n:
                return time.monotonic()
            time.sleep(0.2)
    raise TimeoutError(f"{user}: not absorbed within {timeout:.0f} s")


def import_file(pairs: list[dict], user: str) -> subprocess.CompletedProcess:
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as fh:
        json.dump(pairs, fh)
    return subprocess.run([sys.executable, "-m", "steerposer.cli", "ratings", "import",
                           "--user", user, fh.name], capture_output=True, text=True,
                          cwd=REPO, timeout=600)


def timed_import(bus, pairs, items, concepts, batch, tag):
    """Measurements 1 and 2: (bare seconds, import seconds, CLI seconds)."""
    from rich.progress import track

    from schemas.llm import KEY_PROJECT, ProjectReply, ProjectRequest

    t0 = time.monotonic()
    for i in track(range(0, len(items), batch), description="bare passes", transient=True):
        bus.request(KEY_PROJECT, ProjectRequest(items=items[i:i + batch], concepts=concepts),
                    ProjectReply, timeout=600)
    bare = time.monotonic() - t0
    print(f"bare: {len(items)} texts x {len(concepts)} concepts in {bare:.1f} s "
          f"({len(items) / bare:.1f} texts/s)", flush=True)

    # 2. the same texts imported, nothing else running
    user = f"bench-imp-{tag}"
    t0 = time.monotonic()
    r = import_file(pairs, user)
    if r.returncode != 0:
        raise SystemExit(r.stderr)
    cli_s = time.monotonic() - t0
    done = wait_absorbed(bus, user, len(items), timeout=max(600.0, 10 * bare), progress="import")
    imported = done - t0
    print(f"import: {len(items)} ratings absorbed in {imported:.1f} s (the CLI took "
          f"{cli_s:.1f} s); {imported / bare:.2f}x bare", flush=True)
    return bare, imported, cli_s


def main() -> int:
    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from schemas.events import RatingSubmitted
    from schemas.llm import KEY_VECTORS, ProjectItem, VectorsReply, VectorsRequest
    from spine.bus import Bus
    from spine.errors import RequestFailed
    from steerposer.eval import heldout, plan
    from steerposer.eval.runner import EvalRunner, new_tag

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ratings", type=int, default=10_000, help="ratings in the timed import")
    ap.add_argument("--during", type=int, default=2_000,
                    help="ratings in the import that runs under the rate and asks")
    ap.add_argument("--batch", type=int, default=16, help="texts per bare request")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "import")
    ap.add_argument("--only-during", action="store_true", help="measurement 3 only")
    args = ap.parse_args()
    if args.ratings < 2 or args.during < 2 or args.batch < 1:
        ap.error("--ratings and --during need at least 2, --batch at least 1")
    bus = Bus.open("bench")
    for name in ("event_log", "llm_steer", "sim", "planner", "calibrator"):
        if not bus.is_alive(name, timeout=3.0):
            print(f"bench_import: {name} is not running (start the stack: steerposer up)",
                  file=sys.stderr)
            return 1
    tag = new_tag()
    concepts = [v.concept for v in bus.request(KEY_VECTORS, VectorsRequest(), VectorsReply,
                                               timeout=60).vectors]

    # 1. bare forward passes over the texts of the timed import
    pairs = make_pairs(args.ratings // 2, f"b{tag}")
    items = [ProjectItem(query=p["input"], continuation=c) for p in pairs
             for c in (p["compliant_continuation"], p["non_compliant_continuation"])]
    bare = imported = cli_s = float("nan")
    if not args.only_during:
        bare, imported, cli_s = timed_import(bus, pairs, items, concepts, args.batch, tag)

    # 3. the robot while an import drains
    runner = EvalRunner(bus, f"{tag}-imp", progress=False)
    seeds = heldout.scene_seeds(777, 5)
    phrasings = heldout.phrasings()
    # the rater's rating changes the rater's alpha (and so the decided object and which
    # LMP code is cached): the timed asks are another user's, whose alpha stays put
    rater, asker = f"bench-live-{tag}", f"bench-ask-{tag}"

    asked = [0]

    def ask(k: int, user: str | None = None):
        """Phrasing and scene k, as a new episode (its own index)."""
        asked[0] += 1
        spec = plan.RunSpec(index=asked[0], experiment="bench", condition="import",
                            user_id=user or asker,
                            instruction=phrasings[k % len(phrasings)],
                            phrasing=phrasings[k % len(phrasings)], phrasing_id=k,
                            scene_seed=seeds[k], repeat=k, alpha_override=None,
                            target="apple")
        started = time.monotonic()
        result = runner.run_one(spec)
        if result.closed is None:
            raise RuntimeError(f"episode {result.episode_id} did not close: {result.error}")
        return result, time.monotonic() - started

    rated, _ = ask(4, rater)
    for k in range(2):   # untimed first: the asks below find the same LMP caches
        ask(k)
    idle = [ask(k) for k in range(2)]
    time.sleep(5)   # the eager decision curves of those episodes are done
    busy_user = f"bench-bg-{tag}"
    r = import_file(make_pairs(args.during // 2, f"d{tag}"), busy_user)
    if r.returncode != 0:
        print(r.stderr, file=sys.stderr)
        return 1
    # "during" = while the backlog drains: once the calibrator has stored every rating
    # of the import (the seconds of the import's own ingestion are the CLI's time)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=busy_user), AlphaReply,
                                timeout=10)
            counted = max((a.n_ratings for a in reply.alphas), default=0)
            if counted + reply.pending >= args.during // 2 * 2:
                break
        except RequestFailed:
            pass
        time.sleep(0.2)
    first = rated
    rating = RatingSubmitted(source="bench", user_id=rater, episode_id=first.episode_id,
                             score=-1.0, query=first.spec.instruction,
                             continuation=f"The robot brought the {first.closed.chosen_object}.",
                             origin="episode")
    started = time.monotonic()
    bus.publish(rating)
    while True:
        reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=rater,
                                                    rating_event_id=rating.event_id),
                            AlphaReply, timeout=10)
        if reply.rating_applied or time.monotonic() - started > 60:
            break
        time.sleep(0.02)
    rate_s = time.monotonic() - started
    backlog_then = bus.request(KEY_ALPHA, AlphaRequest(user_id=busy_user), AlphaReply,
                               timeout=10).pending
    busy = [ask(k) for k in range(2)]
    still = bus.request(KEY_ALPHA, AlphaRequest(user_id=busy_user), AlphaReply,
                        timeout=10).pending
    wait_absorbed(bus, busy_user, 2 * (args.during // 2), timeout=1800, progress="drain")
    idle_s = statistics.median(s for _, s in idle)
    busy_s = statistics.median(s for _, s in busy)
    rows = [] if args.only_during else [
        ("import / bare forward passes", f"{imported / bare:.2f}x", "<= 1.5x",
         f"{imported:.0f} s / {bare:.0f} s, {len(items)} ratings x {len(concepts)} concepts")]
    rows += [
        ("live rating -> new alpha, during an import", f"{rate_s:.2f} s", "<= 2 s",
         f"{backlog_then} ratings of the import pending then"),
        ("ask during an import / idle ask", f"{busy_s / idle_s:.2f}x", "<= 1.5x",
         f"{busy_s:.1f} s / {idle_s:.1f} s (medians of 2); {still} pending after the asks"),
    ]
    table = ("| measure | result | target | detail |\n|---|---|---|---|\n"
             + "\n".join(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows))
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(table + "\n")
    args.out.with_suffix(".json").write_text(json.dumps({
        "ratings": len(items), "concepts": concepts, "bare_seconds": bare,
        "import_seconds": imported, "cli_seconds": cli_s, "rate_seconds": rate_s,
        "idle_ask_seconds": [s for _, s in idle], "busy_ask_seconds": [s for _, s in busy],
        "pending_at_rate": backlog_then, "pending_after_asks": still}, indent=1))
    bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
