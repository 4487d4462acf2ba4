"""A file of rated pairs (the dataset format: ``input``, ``compliant_continuation``,
``non_compliant_continuation``) and the RatingSubmitted events an import makes of it.

``steerposer ratings import`` and the evaluation's reference users both import this way,
so the same file gives the same event ids (a content hash) whoever imports it.
"""
from __future__ import annotations

import hashlib
import json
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
    return data


def import_events(user: str, pairs: list[dict], source: str = "cli"):
    """Each pair: the compliant continuation liked (+1), the other disliked (-1).

    Ids are a hash of (user, query, continuation, score): importing a file twice
    stores it once.
    """
    out = []
    for item in pairs:
        for cont, score in ((item["compliant_continuation"], 1.0),
                            (item["non_compliant_continuation"], -1.0)):
            digest = hashlib.sha256(json.dumps([user, item["input"], cont, score])
                                    .encode()).hexdigest()[:32]
            out.append(RatingSubmitted(event_id="imp" + digest, source=source, user_id=user,
                                       score=score, query=item["input"], continuation=cont,
                                       origin="import"))
    return out
