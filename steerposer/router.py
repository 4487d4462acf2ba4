"""A local Zenoh router: ``python -m steerposer.router [--listen tcp/127.0.0.1:7447]``.

There is no ``zenohd`` on PyPI or Debian; a Python session in router mode does the same
job on one machine. In compose, the ``eclipse/zenoh`` image plays this part.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading

from steerposer.bus import open_router
from steerposer.settings import CommonSettings


def main(argv: list[str] | None = None) -> int:
    settings = CommonSettings()
    ap = argparse.ArgumentParser(prog="python -m steerposer.router", description=__doc__)
    ap.add_argument("--listen", action="append",
                    help=f"endpoint to listen on (default {settings.zenoh_router})")
    args = ap.parse_args(argv)
    try:
        session = open_router(settings, listen=args.listen)
    except Exception as e:  # port taken, bad endpoint
        print(f"router: cannot listen on {args.listen or settings.zenoh_router}: {e}",
              file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router: listening on {args.listen or [settings.zenoh_router]}", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
