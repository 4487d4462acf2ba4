"""A producer process for durability tests.

    python tests/helpers/producer.py SOURCE N ACKED_FILE [--user U] [--flush-timeout S]
                                     [--every S] [--kind rating|error]

Publishes N RatingSubmitted events from source SOURCE as fast as it can (or one every
``--every`` seconds), appends the id of every event the event log acknowledges to
ACKED_FILE (one per line, flushed), then waits for the outbox to drain. Exit 0 when
everything was acknowledged, 3 if not. ``--kind error``: ErrorRaised events instead,
which no service acts on (a stream beside a running stack that costs it nothing).
"""
import argparse
import sys
import threading
import time

from schemas.events import ErrorRaised, RatingSubmitted
from spine.bus import Bus


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("source")
    ap.add_argument("n", type=int)
    ap.add_argument("acked_file")
    ap.add_argument("--user", default="producer-user")
    ap.add_argument("--flush-timeout", type=float, default=120.0)
    ap.add_argument("--every", type=float, default=0.0)
    ap.add_argument("--kind", choices=["rating", "error"], default="rating")
    args = ap.parse_args()
    bus = Bus.open(args.source, retry_base=0.3, retry_cap=1.0)
    lock = threading.Lock()
    out = open(args.acked_file, "a", buffering=1)  # noqa: SIM115 - written until the process dies

    def on_ack(ids):
        with lock:
            out.write("".join(i + "\n" for i in ids))
            out.flush()

    bus.on_ack = on_ack
    for i in range(args.n):
        if args.kind == "error":
            bus.publish(ErrorRaised(source=args.source, code="test_stream", message=f"n{i}"))
        else:
            bus.publish(RatingSubmitted(source=args.source, user_id=args.user,
                                        score=1 if i % 2 else -1, query=f"q{i}"))
        if args.every:
            time.sleep(args.every)
    ok = bus.flush(args.flush_timeout)
    bus.close()
    return 0 if ok else 3


if __name__ == "__main__":
    sys.exit(main())
