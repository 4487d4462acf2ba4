"""Hypothesis strategies for hostile payloads, shared by the fuzz tests.

A case is bytes to put on the wire. Three families:

- ``garbage``: not a JSON object at all (random bytes, broken or non-object JSON,
  nesting thousands deep, invalid UTF-8);
- ``mutated(base)``: a valid request or event with one to three changes: a field
  dropped, an unknown field added, a value swapped for one of another type or an
  extreme one (huge numbers and strings, NaN, control characters, traversal names);
- ``oversized``: more than the bus takes (built once per run; they are big).
"""
from __future__ import annotations

import json
from typing import Any

from hypothesis import strategies as st

#: Values that confuse types, ranges and encodings.
CONFUSERS: list[Any] = [
    None, True, False, 0, -1, 1, 2**31, 2**63, -2**63, 10**30, 1e308, -1e308, 1e-308, 0.5,
    "", " ", "x", "NaN", "1", "true", "\x00", "\u202e", "../../etc/passwd", "/etc/passwd",
    "steerposer/**", "a" * 70, "é" * 300, "x" * 250_000, [], [None], [1, "a"], [[[]]], {},
    {"a": 1}, {"type": "task_requested"}, list(range(2000)),
]
LITERAL_CONFUSERS = ["NaN", "Infinity", "-Infinity", "1e999999", "-0", "01", "[" * 3000 + "]" * 3000]


class JsonRequest:
    """A JSON document sent as a request without validation (``bus.request`` takes a
    model; this stands in for one that the schema would refuse)."""

    def __init__(self, doc: Any):
        self._json = json.dumps(doc)

    def model_dump_json(self) -> str:
        return self._json


def raw_query(session, key: str, raw: bytes, timeout: float) -> list[tuple[str, bytes]]:
    """Send ``raw`` bytes as a query on ``key``; every reply as ("ok"|"err", payload).

    Raw Zenoh on purpose: the server side is under test, not the bus's client."""
    import zenoh

    out = []
    for reply in session.get(key, payload=raw, target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
        if reply.ok is not None:
            out.append(("ok", reply.ok.payload.to_bytes()))
        else:
            out.append(("err", reply.err.payload.to_bytes()))
    return out


garbage = st.one_of(
    st.binary(max_size=600),
    st.text(max_size=300).map(str.encode),
    st.sampled_from([b"", b"{", b"}", b"null", b"[]", b"1", b'"x"', b"{]", b'{"a":}',
                     b"\xff\xfe{}", b"{" * 5000, b"[" * 100_000 + b"]" * 100_000,
                     b'{"a": "\xed\xa0\x80"}', b"\x00" * 64]),
    st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) |
                 st.text(max_size=20),
                 lambda kids: st.lists(kids, max_size=4), max_leaves=20)
      .map(lambda v: json.dumps(v).encode()),
)


def _literal(value_text: str, base: dict, field: str) -> bytes:
    """``base`` with ``field`` replaced by raw JSON text (NaN, 1e999999, deep nesting)."""
    marker = "\u0001MARK\u0001"
    doc = dict(base)
    doc[field] = marker
    return json.dumps(doc).replace(json.dumps(marker), value_text).encode()


@st.composite
def mutated(draw, base: dict, extra_fields: tuple[str, ...] = ()) -> bytes:
    doc = json.loads(json.dumps(base))
    fields = sorted(set(doc) | set(extra_fields))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "add", "swap", "swap", "swap", "literal", "nest"]))
        if op == "drop" and doc:
            doc.pop(draw(st.sampled_from(sorted(doc))), None)
        elif op == "add":
            doc[draw(st.text(min_size=1, max_size=12))] = draw(st.sampled_from(CONFUSERS))
        elif op == "swap" and fields:
            doc[draw(st.sampled_from(fields))] = draw(st.one_of(
                st.sampled_from(CONFUSERS), st.integers(), st.floats(),
                st.text(max_size=40)))
        elif op == "literal" and fields:
            return _literal(draw(st.sampled_from(LITERAL_CONFUSERS)), doc,
                            draw(st.sampled_from(fields)))
        elif op == "nest" and fields:
            f = draw(st.sampled_from(fields))
            doc[f] = {"value": doc.get(f)} if draw(st.booleans()) else [doc.get(f)]
    return json.dumps(doc).encode()


def hostile(base: dict, extra_fields: tuple[str, ...] = ()) -> st.SearchStrategy[bytes]:
    return st.one_of(garbage, mutated(base, extra_fields), mutated(base, extra_fields))


def oversized(limit: int) -> list[bytes]:
    """Payloads just over ``limit`` bytes: one long string, one long list, deep nesting."""
    return [json.dumps({"sql": "x" * (limit + 1)}).encode(),
            json.dumps({"names": ["apple"] * (limit // 8)}).encode(),
            b"[" * (limit + 1)]
