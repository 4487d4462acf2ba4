"""CLI verbs of preferences: ``rate``, ``ratings import``, ``alpha [validate]``."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from pydantic import ValidationError

from steerposer.cli_args import between, name
from steerposer.cli_common import call, connect, print_table, require_alive
from steerposer.cli_errors import CliError
from steerposer.rated_pairs import import_events, load_rated_pairs

LIKE_WORDS = {"like": 1.0, "+1": 1.0, "1": 1.0, "up": 1.0,
              "dislike": -1.0, "-1": -1.0, "down": -1.0}


def _user(name: str) -> str:
    import re

    from schemas.events import NAME_PATTERN

    if not re.match(NAME_PATTERN, name):
        raise argparse.ArgumentTypeError(f"bad user name {name!r} (letters, digits, _ . -)")
    return name


def _score(args) -> tuple[str, float]:
    raw = str(args.score).strip().lower()
    if args.stars:
        try:
            s = float(raw)
        except ValueError:
            raise CliError(f"--stars needs a number from 1 to 5, got {args.score!r}", 2) from None
        if not 1 <= s <= 5:
            raise CliError(f"a star score is between 1 and 5, got {s:g}", 2)
        return "stars", s
    if raw not in LIKE_WORDS:
        raise CliError(f"--score is like/dislike (or +1/-1); use --stars for 1-5, got "
                       f"{args.score!r}", 2)
    return "binary", LIKE_WORDS[raw]


def episode_text(payload: dict) -> tuple[str, str]:
    """An episode as the interaction text a rating is projected from."""
    if payload.get("task_kind") == "put_into":
        # what the user rates is where it went: the receptacle, not the object carried
        thing = payload.get("grasped_object") or "object"
        where = payload.get("placed_in") or payload.get("chosen_object")
        did = (f"The robot put the {thing} into the {where.replace('_', ' ')}." if where
               else f"The robot put the {thing} nowhere.")
        return payload.get("instruction", ""), did
    obj = payload.get("grasped_object") or payload.get("chosen_object")
    did = f"The robot brought the {obj}." if obj else "The robot brought nothing."
    return payload.get("instruction", ""), did


def cmd_rate(args: argparse.Namespace) -> int:
    from schemas.events import RatingSubmitted
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest

    scale, score = _score(args)
    with connect() as bus:
        require_alive(bus, "event_log")
        rows = call(bus, QUERY_KEY, QueryRequest(sql=(
            "select type, user_id, payload from events where episode_id = "
            f"'{args.episode}' and type in ('task_requested', 'episode_closed') "
            "order by seq")), QueryReply).rows
        if not rows:
            raise CliError(f"unknown episode {args.episode!r} (see `steerposer query "
                           "\"select episode_id, user_id from events where "
                           "type='episode_closed'\"`)", 1)
        owner = rows[0][1]
        if owner != args.user:
            raise CliError(f"episode {args.episode} belongs to {owner!r}, not "
                           f"{args.user!r}", 1)
        closed = [json.loads(r[2]) for r in rows if r[0] == "episode_closed"]
        if not closed:
            raise CliError(f"episode {args.episode} has not finished yet; rate it once "
                           "`steerposer ask` has printed its result", 1)
        earlier = call(bus, QUERY_KEY, QueryRequest(sql=(
            "select payload->>'$.scale', payload->>'$.score' from events where type = "
            f"'rating_submitted' and episode_id = '{args.episode}' and user_id = "
            f"'{args.user}' order by seq")), QueryReply).rows
        task = json.loads(rows[0][2])
        query, continuation = episode_text(closed[-1] if closed else task)
        event = RatingSubmitted(source="cli", user_id=args.user, episode_id=args.episode,
                                scale=scale, score=score, query=query,
                                continuation=continuation, origin="episode")
        bus.publish(event)
        if not bus.flush(timeout=10):
            raise CliError("the rating was not acknowledged by event_log in 10 s; it is "
                           "re-sent when the log is back only while this process runs", 1)
        obj = closed[-1].get("chosen_object") or closed[-1].get("grasped_object")
        after = _wait_for_alpha(bus, args.user, closed[-1].get("attributes") or [],
                                event.event_id, args.wait)
    replaced = [f"{_score_words(sc, float(v))}" for sc, v in earlier]
    if args.json:
        print(json.dumps({"rating_id": event.event_id, "episode_id": args.episode,
                          "user_id": args.user, "score": score, "scale": scale, "object": obj,
                          "replaces": replaced[-1] if replaced else None,
                          "alpha": {a.concept: a.alpha for a in after}}))
    else:
        what = f" (the robot chose {obj})" if obj else ""
        print(f"rated {args.episode}{what} for {args.user}: {_score_words(scale, score)}")
        if replaced:
            print(f"  this replaces your earlier rating of it ({replaced[-1]}); only the "
                  "latest rating of an episode counts")
        listed = closed[-1].get("objects") or []
        if listed and len(listed) < 2:
            print(f"  the table held only {listed[0]}: there was nothing to choose, so this "
                  "rating teaches no episode alpha (it still counts as a rated text)")
        for a in after:
            print(f"  {a.concept} alpha is now {a.alpha:+.2f} ({_alpha_origin(a)})")
            if a.out_of_reach:
                print(f"  {_out_of_reach_words(a)}")
            if a.all_disliked:
                print(f"  {_all_disliked_words(a)}")
        if not after:
            print("  the calibrator updates alpha from it in the background "
                  "(`steerposer alpha --user " + args.user + "`)")
    return 0


def _score_words(scale: str, score: float) -> str:
    if scale == "binary":
        return "like" if score > 0 else "dislike"
    return f"{score:g} stars"


def _alpha_origin(a) -> str:
    if a.method == "episodes":
        return (f"from rated episodes: explains {a.episodes_explained} of "
                f"{a.episodes_rated}; the paper's text alpha is {a.text_alpha:+.2f}")
    if a.method == "text_level":
        return (f"from {a.n_ratings} rated texts: a liked one is further along "
                f"{a.concept} than a disliked one {a.text_level:.0%} of the time, so the "
                f"alpha at which the robot picks the {a.reference_object} (the reference "
                f"object of that level); the paper's formula gives {a.text_alpha:+.2f}")
    if not a.relevant:
        return f"not steering: {a.reason or 'irrelevant to this user'}"
    return f"the paper's formula over {a.n_ratings} rated texts"


def _all_disliked_words(a) -> str:
    return (f"you disliked every object the robot picks for those requests at any "
            f"{a.concept} alpha ({', '.join(a.all_disliked)}): what you want is out of reach "
            f"of {a.concept} steering, so the alpha stays as far from your dislikes as it goes")


def _out_of_reach_words(a) -> str:
    it = "it" if len(a.out_of_reach) == 1 else "them"
    return (f"you liked {', '.join(a.out_of_reach)}, but the robot picks {it} at no "
            f"{a.concept} alpha for those requests: steering {a.concept} cannot bring {it}, "
            "so the alpha follows your other ratings")


def _wait_for_alpha(bus, user: str, concepts: list[str], rating_id: str, seconds: float):
    """The calibrator's alpha for the episode's concepts once it has taken in the rating
    (or whatever it has after ``seconds``); [] without a calibrator."""
    import time

    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest
    from spine.errors import RequestFailed, Unavailable

    if seconds <= 0 or not concepts or not bus.is_alive("calibrator", timeout=1.0):
        return []
    deadline = time.monotonic() + seconds
    current: list = []
    while True:
        try:
            reply = bus.request(KEY_ALPHA, AlphaRequest(user_id=user, rating_event_id=rating_id),
                                AlphaReply, timeout=5)
            current = [a for a in reply.alphas if a.concept in concepts]
            applied = bool(reply.rating_applied)
        except (RequestFailed, Unavailable, TimeoutError):
            current, applied = [], False
        if applied or time.monotonic() > deadline:
            return current
        time.sleep(0.1)


def check_import_limits(path: Path, pairs: list[dict] | None = None) -> None:
    """The import limits (CommonSettings ``import_max_*``): the file before it is read,
    then its pairs. A clear error beats a backlog that takes the calibrator hours."""
    from spine.settings import CommonSettings

    limits = CommonSettings()
    if pairs is None:
        if path.is_dir():
            raise CliError(f"{path} is a directory; give the JSON file of rated pairs", 2)
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise CliError(f"no such file: {path}", 2) from None
        except OSError as e:
            raise CliError(f"cannot read {path}: {e.strerror}", 2) from None
        if size > limits.import_max_bytes:
            raise CliError(f"{path} is {size / 1e6:.1f} MB; one import takes at most "
                           f"{limits.import_max_bytes / 1e6:g} MB (split the file, or raise "
                           "STEERPOSER_IMPORT_MAX_BYTES)", 2)
        return
    if len(pairs) > limits.import_max_pairs:
        raise CliError(f"{path} has {len(pairs)} rated pairs; one import takes at most "
                       f"{limits.import_max_pairs} (split the file, or raise "
                       "STEERPOSER_IMPORT_MAX_PAIRS)", 2)
    longest = limits.import_max_text_chars
    for i, item in enumerate(pairs):
        for k in ("input", "compliant_continuation", "non_compliant_continuation"):
            if len(item[k]) > longest:
                raise CliError(f"{path}: item {i} {k} is {len(item[k])} characters; a text "
                               f"is at most {longest} (STEERPOSER_IMPORT_MAX_TEXT_CHARS)", 2)


def _already_imported(bus, user: str) -> set[str]:
    """Event ids of the user's imported ratings already in the log."""
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest

    reply = call(bus, QUERY_KEY, QueryRequest(sql=(
        "select event_id from events where type = 'rating_submitted' and user_id = "
        f"'{user}' and event_id like 'imp%'"), max_rows=1_000_000), QueryReply, timeout=60)
    return {r[0] for r in reply.rows}


def cmd_ratings_import(args: argparse.Namespace) -> int:

    path = Path(args.file)
    check_import_limits(path)
    pairs = load_rated_pairs(path)
    check_import_limits(path, pairs)
    try:
        events = import_events(args.user, pairs, concept=args.concept)
    except ValidationError as e:
        raise CliError(f"{args.file}: {e.errors()[0]['msg']}", 2) from None
    unique = list({ev.event_id: ev for ev in events}.values())
    with connect() as bus:
        require_alive(bus, "event_log")
        known = _already_imported(bus, args.user)
        new = [ev for ev in unique if ev.event_id not in known]
        for ev in new:
            bus.publish(ev)
    about: dict[str, int] = {}
    for item in pairs:
        key = item.get("concept", args.concept) or "any"
        about[key] = about.get(key, 0) + 1
    msg = {"user_id": args.user, "pairs": len(pairs), "ratings": len(events),
           "new": len(new), "already_in_log": len(unique) - len(new),
           "repeated_in_file": len(events) - len(unique), "pairs_by_concept": about}
    if args.json:
        print(json.dumps(msg))
        return 0
    print(f"imported {len(pairs)} rated pairs for {args.user}: {len(new)} new ratings"
          + (f", {msg['already_in_log']} already in the log" if msg["already_in_log"] else "")
          + (f", {msg['repeated_in_file']} repeated within the file"
             if msg["repeated_in_file"] else ""))
    if set(about) != {"any"}:
        print("  about: " + ", ".join(f"{c} {n}" for c, n in sorted(about.items()))
              + " pairs (a pair teaches only the concept it is about)")
    if new:
        print(f"  the calibrator takes them in in the background; `steerposer alpha --user "
              f"{args.user}` shows how many are still pending")
    return 0


def _alpha_from_log(bus, user: str, concept: str | None):
    """The latest AlphaUpdated per concept from the log (when the calibrator is down)."""
    from schemas.events import AlphaUpdated
    from schemas.log import QUERY_KEY, QueryReply, QueryRequest

    where = f" and payload->>'$.concept' = '{concept}'" if concept else ""
    rows = call(bus, QUERY_KEY, QueryRequest(sql=(
        "select payload from (select payload, row_number() over (partition by "
        "payload->>'$.concept' order by seq desc) rn from events where type = "
        f"'alpha_updated' and user_id = '{user}'{where}) where rn = 1")), QueryReply).rows
    return [AlphaUpdated.model_validate_json(r[0]) for r in rows]


def cmd_alpha(args: argparse.Namespace) -> int:
    if args.action == "validate":
        return cmd_alpha_validate(args)
    from schemas.calibrator import KEY_ALPHA, AlphaReply, AlphaRequest

    with connect(durable=False) as bus:
        pending = None
        if bus.is_alive("calibrator", timeout=1.0):
            reply = call(bus, KEY_ALPHA, AlphaRequest(user_id=args.user, concept=args.concept),
                         AlphaReply)
            alphas, pending = reply.alphas, reply.pending
            origin = "calibrator"
        elif bus.is_alive("event_log", timeout=1.0):
            alphas = _alpha_from_log(bus, args.user, args.concept)
            origin = "event log (calibrator not running)"
            if not alphas:
                raise CliError(f"no alpha for user {args.user!r} in the log, and the "
                               "calibrator is not running", 1)
        else:
            raise CliError("neither the calibrator nor the event log is running "
                           "(`steerposer up`)", 1)
    if args.json:
        def one(a):
            return {"concept": a.concept, "alpha": a.alpha,
                    "relevant": a.relevant, "n_ratings": a.n_ratings,
                    "method": a.method, "text_alpha": a.text_alpha, "reason": a.reason,
                    "episodes_explained": a.episodes_explained,
                    "episodes_rated": a.episodes_rated, "out_of_reach": a.out_of_reach,
                    "all_disliked": a.all_disliked,
                    "text_level": a.text_level, "reference_object": a.reference_object,
                    "layers": [layer.model_dump() for layer in a.layers]}
        # one shape with or without --concept, so scripts need not guess
        print(json.dumps({"user_id": args.user, "alpha": {a.concept: a.alpha for a in alphas},
                          "pending": pending, "concepts": [one(a) for a in alphas]}))
        return 0
    if pending:
        print(f"{pending} of {args.user}'s ratings are still being taken in (an import is "
              "absorbed in the background, behind live episodes): the alphas below do not "
              "count them yet")
    for a in alphas:
        print(f"{a.user_id} / {a.concept}: alpha = {a.alpha:+.2f} steers: {_alpha_origin(a)}"
              f"  [{origin}]")
        if a.out_of_reach:
            print(f"  {_out_of_reach_words(a)}")
        if a.all_disliked:
            print(f"  {_all_disliked_words(a)}")
        if a.method in ("episodes", "text_level"):
            winner = "rated episodes win" if a.method == "episodes" else "the level wins"
            print(f"  the paper's alpha from rated texts: {a.text_alpha:+.2f} (not steering; "
                  f"{winner}); its per-layer table:")
        else:
            print(f"  the paper's alpha from {a.n_ratings} rated interactions, per layer:")
        rows = [[layer.layer, f"{layer.pos:.3f}", f"{layer.neg:.3f}", f"{layer.score:+.3f}",
                 f"{layer.strength:+.3f}"] for layer in a.layers]
        if a.layers:
            import numpy as np
            rows.append(["avg", f"{np.mean([layer.pos for layer in a.layers]):.3f}",
                         f"{np.mean([layer.neg for layer in a.layers]):.3f}",
                         f"{np.mean([layer.score for layer in a.layers]):+.3f}",
                         f"{np.mean([layer.strength for layer in a.layers]):+.3f}"])
        print_table(["layer", "pos", "neg", "score", "strength"], rows)
    return 0


def cmd_alpha_validate(args: argparse.Namespace) -> int:
    from schemas.calibrator import KEY_VALIDATE, ValidateReply, ValidateRequest

    with connect(durable=False) as bus:
        require_alive(bus, "calibrator")
        require_alive(bus, "llm_steer")
        rep = call(bus, KEY_VALIDATE, ValidateRequest(
            user_id=args.user, concept=args.concept or "healthiness",
            train_fraction=args.train_fraction, seed=args.seed), ValidateReply, timeout=1800)
    if args.json:
        print(rep.model_dump_json())
        return 0
    print(f"{rep.user_id} / {rep.concept}: alpha {rep.alpha:+.2f} learned on {rep.n_train} "
          f"ratings (seed {rep.seed}); {rep.pairs} held-out pairs from {rep.n_test} ratings")
    print(f"  prefers the liked continuation: {rep.prefer_liked_at_alpha:.0%} at alpha "
          f"{rep.alpha:+.2f}  vs  {rep.prefer_liked_at_zero:.0%} at alpha 0")
    print(f"  mean log-likelihood margin (liked - disliked, per token): "
          f"{rep.mean_margin_alpha:+.4f} vs {rep.mean_margin_zero:+.4f}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("rate", help="rate an episode (like/dislike, or --stars 1-5)")
    p.add_argument("episode", type=name("episode id"))
    p.add_argument("--user", required=True, type=_user)
    p.add_argument("--score", required=True, help="like|dislike|+1|-1, or 1-5 with --stars")
    p.add_argument("--stars", action="store_true", help="score is 1-5 stars (3 neutral)")
    p.add_argument("--wait", type=between(0, None), default=30.0,
                   help="seconds to wait for the calibrator's new alpha (0: don't)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_rate)

    p = sub.add_parser("ratings", help="bulk ratings")
    rsub = p.add_subparsers(dest="ratings_command", required=True)
    q = rsub.add_parser("import", help="import rated interactions (dataset format: "
                        "compliant = liked, non-compliant = disliked)")
    q.add_argument("file")
    q.add_argument("--user", required=True, type=_user)
    q.add_argument("--concept", type=name("concept"),
                   help="the concept the file's pairs are about (a pair's own 'concept' "
                        "wins): they teach that concept's alpha only. Default: any concept")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_ratings_import)

    p = sub.add_parser("alpha", help="a user's learned alpha (and per layer); "
                       "`alpha validate` checks it on held-out ratings")
    p.add_argument("action", nargs="?", choices=["validate"])
    p.add_argument("--user", required=True, type=_user)
    p.add_argument("--concept", type=_user)
    p.add_argument("--json", action="store_true")
    p.add_argument("--seed", type=between(0, None, kind=int), default=0,
                   help="validate: which ratings are held out")
    p.add_argument("--train-fraction", type=between(0, 1, open_lo=True, open_hi=True),
                   default=0.7, help="validate: share of ratings to learn from (0-1)")
    p.set_defaults(func=cmd_alpha)
