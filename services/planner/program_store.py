"""Programs the model wrote, kept on disk so that a restarted planner is still warm.

The planner answers a repeated LMP call from memory (greedy decoding: the same prompt and
steering give the same code). This store keeps those answers across restarts, one JSON
file per call under ``<data_dir>/lmp_cache/``. An entry is found only under the exact
key it was written with: the LMP, its few-shot prefix and query, the scene objects, the
decision and slots, the steering, and *which model and decoder wrote it* (llm_steer's
model id and ``decoder``), so a new model, another decoder or an edited prompt never gets
an old program. Several planners (a fleet on one data dir) may share the folder: a file
is written whole and then renamed into place.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("steerposer.planner.program_store")

#: How many files the folder keeps; past it, the oldest tenth goes.
DEFAULT_MAX_ENTRIES = 20_000
#: Writes between two counts of the folder (listing it costs more than a write).
_PRUNE_EVERY = 200


class ProgramStore:
    def __init__(self, root: Path, max_entries: int = DEFAULT_MAX_ENTRIES):
        self.root = Path(root)
        self.max_entries = max_entries
        self._writes = 0
        self._lock = threading.Lock()

    @staticmethod
    def _key_text(identity: str, key: tuple) -> str:
        return json.dumps([identity, *key], ensure_ascii=False, separators=(",", ":"))

    def _path(self, key_text: str) -> Path:
        return self.root / f"{hashlib.sha256(key_text.encode()).hexdigest()[:40]}.json"

    def get(self, identity: str, key: tuple) -> dict[str, Any] | None:
        """The saved entry of this call by this model and decoder, or None."""
        key_text = self._key_text(identity, key)
        path = self._path(key_text)
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as e:       # a damaged file is a miss, not an error
            log.warning("ignoring unreadable saved program %s: %s", path.name, e)
            return None
        if not isinstance(entry, dict) or entry.get("key") != key_text \
                or not isinstance(entry.get("code"), str):
            return None
        return entry

    def put(self, identity: str, key: tuple, **fields: Any) -> None:
        """Save one call's result (``code`` and whatever else the caller wants back)."""
        key_text = self._key_text(identity, key)
        path = self._path(key_text)
        entry = {"key": key_text, "saved_at": time.time(), **fields}
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_text(json.dumps(entry, ensure_ascii=False), encoding="utf-8")
            os.replace(tmp, path)
        except OSError as e:                     # a full disk costs speed, not the episode
            log.warning("could not save a program to %s: %s", self.root, e)
            return
        with self._lock:
            self._writes += 1
            due = self._writes % _PRUNE_EVERY == 0
        if due:
            self.prune()

    def prune(self) -> int:
        """Remove the oldest tenth of the files once there are more than ``max_entries``."""
        try:
            files = list(self.root.glob("*.json"))
            if len(files) <= self.max_entries:
                return 0
            files.sort(key=lambda p: p.stat().st_mtime)
            doomed = files[:len(files) - self.max_entries + self.max_entries // 10]
            for p in doomed:
                p.unlink(missing_ok=True)
            return len(doomed)
        except OSError as e:
            log.warning("could not prune %s: %s", self.root, e)
            return 0

    def __len__(self) -> int:
        return sum(1 for _ in self.root.glob("*.json")) if self.root.is_dir() else 0
