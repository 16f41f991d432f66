"""Copying objects between stores by key, checking every checksum on the way."""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from app.storage import ObjectNotFound, Storage
from app.storage.base import CHUNK_SIZE

# Copies at once: each is mostly waiting on a disk or a network round trip.
COPY_THREADS = 8


@dataclass
class CopyOutcome:
    """Sizes of the keys that are in the target now; what was missing or damaged."""

    sizes: dict[str, int] = field(default_factory=dict)
    copied: list[str] = field(default_factory=list)
    reused: int = 0
    missing: list[str] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)


def _copy(source: Storage, target: Storage, key: str) -> tuple[str, int | None, bool]:
    """(key it landed under, size, whether it was copied); size None when missing."""
    try:
        handle = source.open(key)
    except ObjectNotFound:
        return key, None, False
    with handle:
        stored = target.put_stream(handle)
    return stored.key, stored.size, True


def copy_objects(
    source: Storage,
    target: Storage,
    keys: Iterable[str],
    present: set[str],
    progress: Callable[[int], None] | None = None,
) -> CopyOutcome:
    """Copy ``keys`` from ``source`` into ``target`` unless ``present`` says the target
    has them already. A copy whose bytes do not hash to its key is damaged: whatever it
    landed under is removed again (the target keeps only objects under their true key)."""
    outcome = CopyOutcome()

    def one(key: str) -> tuple[str, str, int | None, bool]:
        if key in present:
            return key, key, target.size(key), False
        landed, size, copied = _copy(source, target, key)
        return key, landed, size, copied

    with ThreadPoolExecutor(COPY_THREADS, "backup-copy") as pool:
        for done, (key, landed, size, copied) in enumerate(pool.map(one, keys), 1):
            if size is None:
                outcome.missing.append(key)
            elif landed != key:
                if landed not in present:
                    target.delete(landed)
                outcome.damaged.append(key)
            else:
                outcome.sizes[key] = size
                if copied:
                    outcome.copied.append(key)
                else:
                    outcome.reused += 1
            if progress is not None:
                progress(done)
    return outcome


def store_file(target: Storage, path: Path) -> tuple[str, int]:
    """Put a local file into the store; (key = its SHA-256, size)."""
    with path.open("rb") as handle:
        stored = target.put_stream(handle)
    return stored.key, stored.size


def object_checksum(store: Storage, key: str) -> tuple[str, int] | None:
    """(SHA-256, size) of the object's bytes as stored now; None when it is missing."""
    digest = hashlib.sha256()
    size = 0
    try:
        handle = store.open(key)
    except ObjectNotFound:
        return None
    with handle:
        while chunk := handle.read(CHUNK_SIZE):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def fetch_checked(store: Storage, key: str, target: Path) -> bool:
    """Copy an object into the new file ``target``; False (and no file) when the
    copy's bytes do not hash to ``key``."""
    store.fetch_to(key, target)
    digest = hashlib.sha256()
    with target.open("rb") as handle:
        while chunk := handle.read(CHUNK_SIZE):
            digest.update(chunk)
    if digest.hexdigest() != key:
        target.unlink()
        return False
    return True
