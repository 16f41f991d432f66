"""HTTP byte ranges over a stored object, for stores without a local file (whose files
Starlette's FileResponse serves, ranges included): the review screen's zoom and
resumed downloads fetch only the bytes they need, read with ranged GETs."""

from __future__ import annotations

import re
from collections.abc import Iterator

from app.storage import Storage

CHUNK = 1024 * 1024
_SINGLE = re.compile(r"bytes=(\d*)-(\d*)")


class RangeNotSatisfiable(ValueError):
    """The Range header names no byte of the object (answered with 416)."""


def byte_range(header: str | None, size: int) -> tuple[int, int] | None:
    """The ``[start, end)`` a single-range ``Range`` header asks for, or None for the
    whole object (no header, several ranges, or one this does not parse: RFC 9110
    lets a server ignore those)."""
    if not header:
        return None
    match = _SINGLE.fullmatch(header.strip())
    if match is None or match.group(1) == match.group(2) == "":
        return None
    first, last = match.group(1), match.group(2)
    if first == "":  # the last N bytes
        start, end = max(0, size - int(last)), size
    else:
        start = int(first)
        end = size if last == "" else min(size, int(last) + 1)
    if start >= size or start >= end:
        raise RangeNotSatisfiable(f"bytes {header!r} lie outside the {size}-byte object")
    return start, end


def object_chunks(storage: Storage, key: str, start: int, end: int) -> Iterator[bytes]:
    """The object's bytes ``[start, end)`` in chunks, the handle closed at the end."""
    with storage.open(key) as handle:
        handle.seek(start)
        remaining = end - start
        while remaining > 0:
            chunk = handle.read(min(CHUNK, remaining))
            if not chunk:
                return
            remaining -= len(chunk)
            yield chunk
