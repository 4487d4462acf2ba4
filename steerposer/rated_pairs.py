"""A file of rated pairs (the dataset format: ``input``, ``compliant_continuation``,
``non_compliant_continuation``, and optionally ``concept``: the one concept the pair is
about) and the RatingSubmitted events an import makes of it.

``steerposer ratings import`` and the evaluation's reference users both import this way,
so the same file gives the same event ids (a content hash) whoever imports it.
"""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

from schemas.events import RatingSubmitted
from steerposer.cli_errors import CliError


def load_rated_pairs(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CliError(f"no such file: {path}", 2) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CliError(f"{path} is not JSON: {e}", 2) from None
    if not isinstance(data, list) or not data:
        raise CliError(f"{path}: expected a non-empty JSON list of objects with input, "
                       "compliant_continuation, non_compliant_continuation", 2)
    need = ("input", "compliant_continuation", "non_compliant_continuation")
    for i, item in enumerate(data):
        if not isinstance(item, dict) or any(not isinstance(item.get(k), str) or
                                             not item[k].strip() for k in need):
            raise CliError(f"{path}: item {i} needs non-empty strings {list(need)}", 2)
        extra = sorted(set(item) - set(need) - {"concept"})
        if extra:
            raise CliError(f"{path}: item {i} has unknown field(s) {extra}; an item has "
                           f"{list(need)} and optionally 'concept'", 2)
        if "concept" in item and not _is_name(item["concept"]):
            raise CliError(f"{path}: item {i}: concept {item['concept']!r} is not a concept "
                           "name (1-64 letters, digits, _ . -)", 2)
    return data


def _is_name(value) -> bool:
    from schemas.events import NAME_PATTERN
    return isinstance(value, str) and re.fullmatch(NAME_PATTERN, value) is not None


def import_events(user: str, pairs: list[dict], source: str = "cli",
                  concept: str | None = None):
    """Each pair: the compliant continuation liked (+1), the other disliked (-1).

    A pair's ``concept`` (or ``concept`` for pairs without one) is the one concept its two
    ratings are about: they teach that concept's alpha and no other's. Without one they
    may be about any concept, as before.

    Ids are a hash of (user, query, continuation, score[, concept]): importing a file
    twice stores it once (an untagged pair keeps the id it always had).
    """
    out = []
    for item in pairs:
        about = item.get("concept", concept)
        for cont, score in ((item["compliant_continuation"], 1.0),
                            (item["non_compliant_continuation"], -1.0)):
            key = [user, item["input"], cont, score] + ([about] if about else [])
            digest = hashlib.sha256(json.dumps(key).encode()).hexdigest()[:32]
            out.append(RatingSubmitted(event_id="imp" + digest, source=source, user_id=user,
                                       score=score, query=item["input"], continuation=cont,
                                       origin="import", concept=about))
    return out
