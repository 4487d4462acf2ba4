"""A local Zenoh router: ``python -m spine.router [--listen tcp/127.0.0.1:7447]
[--connect tcp/OTHER:7447]``, and :func:`router_answers`, the one place that probes
whether a router is there.

Routers on several machines join as a mesh: each one connects to the others
(``--connect``, or ``STEERPOSER_ZENOH_ROUTER_PEERS``), and every process stays a client
of its nearest router. A link between routers that drops is re-established by Zenoh
itself; events published meanwhile are re-sent by their producers' outboxes.

There is no ``zenohd`` on PyPI or Debian; a Python session in router mode does the same
job on one machine. In compose, the ``eclipse/zenoh`` image plays this part.

Bus authentication (docs/security.md, "Bus access") is off unless a router config is
given (``--config zenoh/router.json5`` or ``STEERPOSER_ZENOH_ROUTER_CONFIG``), with its
credentials file (``--credentials FILE`` or ``STEERPOSER_ZENOH_CREDENTIALS_FILE``).
``--make-credentials DIR`` writes one: random passwords for the roles of
``zenoh/router.json5``, ``DIR/credentials.txt`` for the router and
``DIR/<user>.password`` for the clients (``STEERPOSER_ZENOH_PASSWORD_FILE``).
"""
from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import sys
import threading
from pathlib import Path

from spine.bus import linger_while_stopping, open_router
from spine.settings import CommonSettings, settings_or_exit

#: The users of zenoh/router.json5: services and the operator's CLI, and read-only viewers.
ROLES = ("steerposer", "viewer")


def router_answers(endpoint: str | None = None, timeout: float = 0.5) -> bool:
    """Whether something accepts TCP connections at the router endpoint (this process's
    ``STEERPOSER_ZENOH_ROUTER`` unless one is given): a check in well under a second,
    where opening a bus to nothing would wait for its connect timeout."""
    endpoint = endpoint or CommonSettings().zenoh_router
    try:
        _proto, addr = endpoint.split("/", 1)
        host, port = addr.rsplit(":", 1)
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            return True
    except (ValueError, OSError):
        return False


def make_credentials(directory: Path, users: tuple[str, ...] = ROLES) -> Path:
    """Write ``credentials.txt`` and one ``<user>.password`` per user, readable by the
    owner only. Existing files are kept (a restart must not change the passwords).

    Also ``credentials-<user>.txt``, a dictionary of that user alone: a router that
    admits only services (the edge router of a robot's machine, ``zenoh/router-edge.json5``)
    uses the ``steerposer`` one."""
    directory.mkdir(parents=True, exist_ok=True)
    dictionary = directory / "credentials.txt"
    if not dictionary.exists():
        lines = []
        for user in users:
            password = secrets.token_urlsafe(24)  # no ':': the dictionary line stays one pair
            _write_private(directory / f"{user}.password", password + "\n")
            lines.append(f"{user}:{password}\n")
        _write_private(dictionary, "".join(lines))
    for user in users:  # also for a volume written before these files existed
        single = directory / f"credentials-{user}.txt"
        password_file = directory / f"{user}.password"
        if not single.exists() and password_file.exists():
            _write_private(single, f"{user}:{password_file.read_text().strip()}\n")
    return dictionary


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    settings = settings_or_exit("router", CommonSettings)
    ap = argparse.ArgumentParser(prog="python -m spine.router", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append",
                    help=f"endpoint to listen on (default {settings.zenoh_router})")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT",
                    help="another router to join as a mesh (repeatable; default "
                    "STEERPOSER_ZENOH_ROUTER_PEERS: "
                    f"{','.join(settings.zenoh_router_peers) or 'none'})")
    ap.add_argument("--config", type=Path, help="Zenoh JSON5 config with authentication "
                    "and access control, e.g. zenoh/router.json5")
    ap.add_argument("--credentials", type=Path, help="user:password dictionary for --config")
    ap.add_argument("--make-credentials", type=Path, metavar="DIR",
                    help="write DIR/credentials.txt and DIR/<user>.password, then exit")
    args = ap.parse_args(argv)
    if args.make_credentials:
        path = make_credentials(args.make_credentials)
        print(f"router: credentials for {', '.join(ROLES)} in {path}", flush=True)
        return 0
    if args.config:
        settings.zenoh_router_config = args.config
    if args.credentials:
        settings.zenoh_credentials_file = args.credentials
    peers = args.connect if args.connect is not None else settings.zenoh_router_peers
    try:
        session = open_router(settings, listen=args.listen, peers=args.connect)
    except Exception as e:  # port taken, bad endpoint, bad or incomplete auth config
        joining = f" (joining {peers})" if peers else ""
        print(f"router: cannot listen on {args.listen or settings.zenoh_router}{joining}: "
              f"{e}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    auth = (f"; authentication and access control from {settings.zenoh_router_config}"
            if settings.zenoh_router_config else "")
    mesh = f"; joining routers {peers}" if peers else ""
    print(f"router: listening on {args.listen or [settings.zenoh_router]}{mesh}{auth}",
          flush=True)
    while not stop.wait(0.5):
        pass
    # Ctrl-C reaches every process of `steerposer up` at once: keep routing while the
    # others stop (their steerposer/stopping/* tokens), so the events they publish on
    # the way out reach the event log and its acknowledgements come back.
    linger_while_stopping(session, limit=20.0)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
