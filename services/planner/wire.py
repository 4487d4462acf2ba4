"""Framing between the planner and its sandbox child: JSON header + raw numpy arrays.

No pickle, on purpose. The child runs untrusted code; if that code ever escaped the
checker it could write anything to the pipe, and unpickling its bytes in the parent
would hand it the parent. A frame is::

    4 bytes  big-endian length of the header
    header   UTF-8 JSON object; "arrays": [{"name", "dtype", "shape"}, ...]
    payload  the arrays' bytes, in order, C-contiguous

Dtypes are limited to a short list and sizes are checked against ``max_bytes`` before
anything is allocated, so a hostile frame can cost the parent at most that much memory.
"""
from __future__ import annotations

import json
import os
import select
import struct
import time
from typing import Any

import numpy as np

ALLOWED_DTYPES = {"float32": np.float32, "uint8": np.uint8, "int32": np.int32}
MAX_HEADER_BYTES = 1 << 20
#: One frame carries at most the five maps of an execute call (4 + 4 + 4 + 16 + 4 MB).
DEFAULT_MAX_BYTES = 48 << 20


class WireError(RuntimeError):
    """A malformed or oversized frame, or a peer that went away."""


class WireTimeout(WireError, TimeoutError):
    """No complete frame within the deadline."""


def encode(header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> bytes:
    arrays = arrays or {}
    specs, blobs = [], []
    for name, array in arrays.items():
        dtype = str(array.dtype)
        if dtype not in ALLOWED_DTYPES:
            raise WireError(f"array {name!r} has dtype {dtype}; allowed: {sorted(ALLOWED_DTYPES)}")
        specs.append({"name": name, "dtype": dtype, "shape": list(array.shape)})
        blobs.append(np.ascontiguousarray(array).tobytes())
    body = json.dumps({**header, "arrays": specs}, separators=(",", ":")).encode("utf-8")
    return struct.pack(">I", len(body)) + body + b"".join(blobs)


def _read_exact(fd: int, n: int, deadline: float | None) -> bytes:
    chunks, remaining = [], n
    while remaining:
        if deadline is not None:
            wait = deadline - time.monotonic()
            if wait <= 0:
                raise WireTimeout("timed out waiting for the peer")
            ready, _, _ = select.select([fd], [], [], wait)
            if not ready:
                raise WireTimeout("timed out waiting for the peer")
        chunk = os.read(fd, min(remaining, 1 << 20))
        if not chunk:
            raise WireError("the peer closed the pipe")
        chunks.append(chunk)
        remaining -= len(chunk)
    return b"".join(chunks)


def read_frame(fd: int, deadline: float | None = None,
               max_bytes: int = DEFAULT_MAX_BYTES) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read one frame from a file descriptor; validate it before allocating its arrays."""
    (length,) = struct.unpack(">I", _read_exact(fd, 4, deadline))
    if length > MAX_HEADER_BYTES:
        raise WireError(f"frame header of {length} bytes is over {MAX_HEADER_BYTES}")
    try:
        header = json.loads(_read_exact(fd, length, deadline).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise WireError(f"frame header is not JSON: {e}") from None
    if not isinstance(header, dict):
        raise WireError("frame header is not a JSON object")
    specs = header.pop("arrays", [])
    if not isinstance(specs, list) or len(specs) > 16:
        raise WireError("frame has a malformed array list")
    plan, total = [], 0
    for spec in specs:
        try:
            name, dtype, shape = spec["name"], spec["dtype"], spec["shape"]
        except (TypeError, KeyError):
            raise WireError("array spec needs name, dtype and shape") from None
        if (not isinstance(name, str) or dtype not in ALLOWED_DTYPES or not isinstance(shape, list)
                or len(shape) > 4 or not all(type(d) is int and 0 <= d <= 10**6 for d in shape)):
            raise WireError(f"bad array spec {spec!r:.200}")
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        nbytes = count * np.dtype(ALLOWED_DTYPES[dtype]).itemsize
        total += nbytes
        if total > max_bytes:
            raise WireError(f"frame arrays exceed {max_bytes} bytes")
        plan.append((name, dtype, shape, nbytes))
    arrays = {}
    for name, dtype, shape, nbytes in plan:
        raw = _read_exact(fd, nbytes, deadline)
        arrays[name] = np.frombuffer(raw, dtype=ALLOWED_DTYPES[dtype]).reshape(shape).copy()
    return header, arrays


def write_frame(fd: int, header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> None:
    data = memoryview(encode(header, arrays))
    while data:
        try:
            written = os.write(fd, data)
        except BrokenPipeError:
            raise WireError("the peer closed the pipe") from None
        data = data[written:]
