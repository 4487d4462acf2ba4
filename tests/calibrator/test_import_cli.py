"""`steerposer ratings import` as users run it: an honest count of what is new, and
limits with clear errors (real router and event_log; no model)."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from schemas.log import QUERY_KEY, QueryReply, QueryRequest

STEERPOSER = str(Path(sys.executable).parent / "steerposer")


def steerposer(*args, env=None):
    return subprocess.run([STEERPOSER, *args], capture_output=True, text=True, timeout=60,
                          env={**os.environ, **(env or {})})


def pairs(n, tag="p"):
    return [{"input": f"{tag} question {i}", "compliant_continuation": f"yes {i}",
             "non_compliant_continuation": f"no {i}"} for i in range(n)]


def count_ratings(bus, user):
    return bus.request(QUERY_KEY, QueryRequest(sql=(
        "select count(*) from events where type = 'rating_submitted' and user_id = "
        f"'{user}'")), QueryReply, timeout=10).rows[0][0]


def test_import_counts_new_and_duplicate_ratings_honestly(bus, service, tmp_path):
    service("event_log", alive="event_log", bus=bus)
    first = tmp_path / "first.json"
    first.write_text(json.dumps(pairs(3)))
    r = steerposer("ratings", "import", "--user", "ivy", str(first), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"user_id": "ivy", "pairs": 3, "ratings": 6, "new": 6,
                                    "already_in_log": 0, "repeated_in_file": 0,
                                    "pairs_by_concept": {"any": 3}}
    # the same pairs again, one of them twice, and one new pair
    again = tmp_path / "again.json"
    again.write_text(json.dumps(pairs(3) + pairs(1) + pairs(1, tag="q")))
    r = steerposer("ratings", "import", "--user", "ivy", str(again))
    assert r.returncode == 0, r.stderr
    assert "2 new ratings, 6 already in the log, 2 repeated within the file" in r.stdout
    deadline = time.monotonic() + 10
    while count_ratings(bus, "ivy") < 8 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert count_ratings(bus, "ivy") == 8


def test_import_limits_refuse_before_anything_is_written(bus, service, tmp_path):
    service("event_log", alive="event_log", bus=bus)
    f = tmp_path / "four.json"
    f.write_text(json.dumps(pairs(4)))
    cases = [({"STEERPOSER_IMPORT_MAX_PAIRS": "3"}, "at most 3"),
             ({"STEERPOSER_IMPORT_MAX_BYTES": "100"}, "MB; one import takes at most"),
             ({"STEERPOSER_IMPORT_MAX_TEXT_CHARS": "5"}, "characters; a text is at most 5")]
    for env, message in cases:
        r = steerposer("ratings", "import", "--user", "ivy", str(f), env=env)
        assert r.returncode == 2 and message in r.stderr, (env, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = steerposer("ratings", "import", "--user", "ivy", str(tmp_path))
    assert r.returncode == 2 and "is a directory" in r.stderr
    assert count_ratings(bus, "ivy") == 0
