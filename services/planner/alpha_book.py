"""Each user's current alpha per concept: the latest AlphaUpdated, from replay and live."""
from __future__ import annotations

import threading
from datetime import datetime

from schemas.events import AlphaUpdated


class AlphaBook:
    """Latest alpha per (user, concept). Updates may arrive out of order (replay racing
    live events): an older ``ts`` never overwrites a newer one."""

    def __init__(self):
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], tuple[datetime, float, bool]] = {}

    def update(self, event: AlphaUpdated) -> None:
        key = (event.user_id, event.concept)
        with self._lock:
            old = self._latest.get(key)
            if old is None or event.ts >= old[0]:
                self._latest[key] = (event.ts, float(event.alpha), bool(event.relevant))

    def alpha(self, user_id: str) -> dict[str, float]:
        """{concept: alpha} for a user; concepts marked not relevant are left out."""
        with self._lock:
            return {concept: value for (user, concept), (_, value, relevant) in self._latest.items()
                    if user == user_id and relevant}

    def __len__(self) -> int:
        with self._lock:
            return len(self._latest)
