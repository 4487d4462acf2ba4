"""argparse types shared by the verbs: a bad value is refused while parsing (exit 2,
before anything connects or loads a model) and the message reads the same everywhere."""
from __future__ import annotations

import argparse
import math
import re
from collections.abc import Callable


def _number(text: str, kind: type) -> float | int:
    try:
        value = kind(text)
    except ValueError:
        noun = "a whole number" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def between(lo: float | None = None, hi: float | None = None, *, kind: type = float,
            open_lo: bool = False, open_hi: bool = False) -> Callable[[str], float | int]:
    """A type for numbers in [lo, hi] (``open_lo``/``open_hi``: exclude that end)."""
    def show(v) -> str:
        return f"{v:,}".replace(",", "_") if kind is int else f"{v:g}"

    if lo is not None and hi is not None:
        span = f"in {'(' if open_lo else '['}{show(lo)}, {show(hi)}{')' if open_hi else ']'}"
    elif lo is not None:
        span = f"{'>' if open_lo else '>='} {show(lo)}"
    else:
        span = f"{'<' if open_hi else '<='} {show(hi)}"

    def parse(text: str):
        value = _number(text, kind)
        if ((lo is not None and (value < lo or (open_lo and value == lo)))
                or (hi is not None and (value > hi or (open_hi and value == hi)))):
            raise argparse.ArgumentTypeError(f"must be {span}, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


#: Seconds to wait: more than 0.
positive_seconds = between(0, None, open_lo=True)
#: A scene or evaluation seed (what ResetRequest and TaskRequested take).
seed = between(0, 2**31 - 1, kind=int)


def non_empty(text: str) -> str:
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    return text


def name(kind: str) -> Callable[[str], str]:
    """A user, episode or concept name: the schemas' NAME_PATTERN (no paths)."""
    def parse(text: str) -> str:
        from schemas.events import NAME_PATTERN

        if not re.fullmatch(NAME_PATTERN, text):  # fullmatch: `$` would pass "x\n"
            raise argparse.ArgumentTypeError(
                f"bad {kind} {text!r} (1-64 letters, digits, _ . -, not starting with . _ -)")
        return text

    parse.__name__ = kind
    return parse
