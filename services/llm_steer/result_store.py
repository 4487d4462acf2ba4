"""The model's results kept on disk beside it, for every data dir and restart.

The engine keeps a choose row's result for as long as its process lives
(:class:`~services.llm_steer.engine.ChoiceCache`); a decision curve, a reference curve, an
episode's decision rows or an imported rating's projections are the same computation in
the next process that asks them (the float32 model is deterministic). A store keeps such
results in one SQLite file per kind and model (``<model_cache_dir>/stats/<model>/
choices.sqlite3`` and ``projections.sqlite3``), so a restarted llm_steer, a fresh data dir
sharing the model cache (an eval, the test suite) or a fleet's other llm_steer finds them
without a forward pass.

A result is found only under the exact text it was written with (by its SHA-256): the
engine's key (for a choose row: the frame, prefix, prompt, options, steering and vector
ids; for a projection: the text, concept, vector id, token position and layers) and an
identity of everything else that decides the numbers (the model, its weights' dtype, the layer
scales, torch's version and the bytes of the code that computes them). The store is best
effort: a file that cannot be opened or written costs a computation, never a request.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger("steerposer.llm_steer.result_store")

#: Rows a file keeps; past it, the oldest tenth goes (a choose row is ~0.6 KB, a
#: projection ~2 KB: a file stays under ~200 MB).
DEFAULT_MAX_ROWS = 100_000
#: Writes between two counts of the rows.
_PRUNE_EVERY = 1000


class ResultStore:
    """``get_many``/``put_many`` of JSON-able results under JSON-able keys."""

    def __init__(self, path: Path, identity: str, max_rows: int = DEFAULT_MAX_ROWS):
        self.path = Path(path)
        self.identity = identity
        self.max_rows = max_rows
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = None
        self._broken = False
        self._writes = 0
        self.hits = 0
        self.misses = 0

    # ------------------------------------------------------------------ keys
    def key_text(self, key: Sequence[Any]) -> str:
        return json.dumps([self.identity, *key], ensure_ascii=False, separators=(",", ":"))

    @staticmethod
    def _digest(text: str) -> str:
        return hashlib.sha256(text.encode()).hexdigest()

    # ------------------------------------------------------------------ file
    def _connect(self) -> sqlite3.Connection | None:
        if self._db is not None or self._broken:
            return self._db
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # several llm_steer processes may share the file: WAL lets them read while
            # one writes, and the timeout waits out another's write
            db = sqlite3.connect(self.path, timeout=10.0, check_same_thread=False,
                                 isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            # a row is found by the SHA-256 of its key's text (a prefix of a few KB is not
            # kept once per row)
            db.execute("CREATE TABLE IF NOT EXISTS results (digest TEXT PRIMARY KEY, "
                       "result TEXT NOT NULL)")
        except (sqlite3.Error, OSError) as e:
            self._fail("open", e)
            return None
        self._db = db
        return db

    def _fail(self, what: str, error: Exception) -> None:
        # once: a store that failed is left alone for the rest of the process
        log.warning("result store %s: could not %s (%s); its results are computed instead",
                    self.path, what, error)
        self._broken = True
        if self._db is not None:
            with contextlib.suppress(sqlite3.Error):
                self._db.close()
            self._db = None

    # ------------------------------------------------------------------ rows
    def get_many(self, keys: Sequence[Sequence[Any]]) -> list[Any | None]:
        """The stored result of each key, or None where there is none."""
        found: list[Any | None] = [None] * len(keys)
        if not keys:
            return found
        digests = [self._digest(self.key_text(k)) for k in keys]
        with self._lock:
            db = self._connect()
            if db is None:
                return found
            try:
                marks = ",".join("?" * len(digests))
                rows = db.execute(f"SELECT digest, result FROM results "   # noqa: S608
                                  f"WHERE digest IN ({marks})", digests).fetchall()
            except sqlite3.Error as e:
                self._fail("read", e)
                return found
        stored = dict(rows)
        for i, digest in enumerate(digests):
            hit = stored.get(digest)
            if hit is None:
                continue
            try:
                found[i] = json.loads(hit)
            except ValueError:           # a damaged row is a miss
                continue
        n = sum(r is not None for r in found)
        self.hits += n
        self.misses += len(keys) - n
        return found

    def put_many(self, items: Sequence[tuple[Sequence[Any], Any]]) -> None:
        """Keep each (key, JSON-able result)."""
        if not items:
            return
        rows = [(self._digest(self.key_text(key)), json.dumps(result, separators=(",", ":")))
                for key, result in items]
        with self._lock:
            db = self._connect()
            if db is None:
                return
            try:
                db.executemany("INSERT OR REPLACE INTO results VALUES (?, ?)", rows)
                self._writes += len(rows)
                if self._writes >= _PRUNE_EVERY:
                    self._writes = 0
                    self._prune(db)
            except sqlite3.Error as e:
                self._fail("write", e)

    def _prune(self, db: sqlite3.Connection) -> None:
        (count,) = db.execute("SELECT count(*) FROM results").fetchone()
        if count > self.max_rows:
            drop = count - self.max_rows + self.max_rows // 10
            db.execute("DELETE FROM results WHERE rowid IN "
                       "(SELECT rowid FROM results ORDER BY rowid LIMIT ?)", (drop,))

    def __len__(self) -> int:
        with self._lock:
            db = self._connect()
            if db is None:
                return 0
            try:
                return int(db.execute("SELECT count(*) FROM results").fetchone()[0])
            except sqlite3.Error:
                return 0
