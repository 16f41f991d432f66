"""The storage interface services use: content-addressed objects keyed by SHA-256.

Services only see ``Storage``; the local folder store is one implementation and an
S3-compatible store can be another (hash while uploading to a temporary key, then copy
to the content key), without touching any service.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import re
import shutil
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, TypeVar

from ml.errors import SeagrassError

CHUNK_SIZE = 1024 * 1024
_KEY_RE = re.compile(r"[0-9a-f]{64}")
T = TypeVar("T")


class StorageError(SeagrassError):
    """A storage operation failed for a reason the caller can report."""


class StorageFull(StorageError):
    """The disk (or quota) under the store is full; nothing was stored."""

    def __init__(self) -> None:
        super().__init__(
            "the file store is full, so nothing was stored; free some space (or ask the "
            "administrator to) and send it again"
        )


# OS errors that mean "no room left": the disk itself, or the user's quota on it.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS


@contextlib.contextmanager
def disk_full_as_storage_full() -> Iterator[None]:
    """Raise StorageFull for a write that ran out of room (callers clean up as usual)."""
    try:
        yield
    except OSError as exc:
        if is_disk_full(exc):
            raise StorageFull() from exc
        raise


class InvalidKey(StorageError, ValueError):
    """A key is not 64 lowercase hex digits (and so could never name a stored object)."""


class ObjectNotFound(StorageError, KeyError):
    """No object is stored under the key."""

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return str(self.args[0]) if self.args else "object not found"


class ObjectTooLarge(StorageError):
    """A stream went past ``max_bytes``; nothing was stored."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"file is larger than the limit of {limit:,} bytes")
        self.limit = limit


@dataclass(frozen=True, slots=True)
class StoredObject:
    """Where an object was stored: its key (SHA-256 hex of the content) and size."""

    key: str
    size: int


def validate_key(key: str) -> str:
    """Return ``key`` if it is 64 lowercase hex digits, else raise InvalidKey.

    Only hex gets through, so no key can contain ``/``, ``..`` or a NUL byte.
    """
    if not isinstance(key, str) or not is_key(key):
        raise InvalidKey(f"invalid storage key {key!r}: expected 64 lowercase hex digits")
    return key


def is_key(name: str) -> bool:
    """Whether ``name`` is a well-formed key (64 lowercase hex digits)."""
    return _KEY_RE.fullmatch(name) is not None


def iter_chunks(
    source: Iterable[bytes] | BinaryIO, chunk_size: int = CHUNK_SIZE
) -> Iterable[bytes]:
    """Chunks of a file-like object (anything with ``read``) or of an iterable of bytes."""
    read = getattr(source, "read", None)
    if read is None:
        yield from source
        return
    while True:
        chunk = read(chunk_size)
        if not chunk:
            return
        yield chunk


class ObjectWriter(ABC):
    """An object being written chunk by chunk; ``commit`` stores it, ``abort`` drops it.

    For callers that receive data push-style (a streaming multipart parser). Use as a
    context manager: leaving the block without ``commit`` aborts.
    """

    @abstractmethod
    def write(self, chunk: bytes | memoryview) -> None:
        """Append ``chunk``; raises ObjectTooLarge (and aborts) once past the limit."""

    @abstractmethod
    def written(self) -> bytes:
        """Everything written so far, so that it can be checked before ``commit``."""

    @abstractmethod
    def commit(self) -> StoredObject:
        """Store what was written under its SHA-256 (or the fixed key) and return it."""

    @abstractmethod
    def abort(self) -> None:
        """Drop what was written; safe to call more than once."""

    @property
    @abstractmethod
    def size(self) -> int:
        """Bytes written so far."""

    def __enter__(self) -> ObjectWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.abort()


class LimitedWriter(ObjectWriter):
    """What every store's writer does with a chunk before keeping it: count it, stop
    past ``max_bytes`` (aborting), hash it. Subclasses keep the bytes (``_keep``)."""

    def __init__(self, max_bytes: int | None, key: str | None) -> None:
        self._max_bytes = max_bytes
        self._key = validate_key(key) if key is not None else None
        self._hash = hashlib.sha256()
        self._size = 0

    @property
    def size(self) -> int:
        return self._size

    @abstractmethod
    def _is_closed(self) -> bool: ...

    @abstractmethod
    def _keep(self, chunk: bytes | memoryview) -> None:
        """Keep a counted, hashed chunk."""

    def write(self, chunk: bytes | memoryview) -> None:
        if self._is_closed():
            raise ValueError("writer is closed")
        self._size += len(chunk)
        if self._max_bytes is not None and self._size > self._max_bytes:
            self.abort()
            raise ObjectTooLarge(self._max_bytes)
        self._hash.update(chunk)
        self._keep(chunk)


class Storage(ABC):
    """Content-addressed object store.

    ``key`` arguments on the put methods are for derived objects (thumbnails) whose
    name is computed from their source rather than from their bytes; leave it out for
    ordinary content, which is then stored once however often it is put.

    ``scratch_dir`` is where the store puts private copies of objects (``materialise``);
    None is the system temp folder.
    """

    scratch_dir: Path | None = None

    @abstractmethod
    def open_writer(self, *, max_bytes: int | None = None, key: str | None = None) -> ObjectWriter:
        """A writer for one new object (see ObjectWriter)."""

    def put_stream(
        self,
        chunks: Iterable[bytes] | BinaryIO,
        *,
        max_bytes: int | None = None,
        key: str | None = None,
    ) -> StoredObject:
        """Store a stream atomically; raises ObjectTooLarge as soon as ``max_bytes`` is
        exceeded, leaving nothing behind."""
        with self.open_writer(max_bytes=max_bytes, key=key) as writer:
            for chunk in iter_chunks(chunks):
                writer.write(chunk)
            return writer.commit()

    def put_bytes(
        self, data: bytes, *, max_bytes: int | None = None, key: str | None = None
    ) -> StoredObject:
        return self.put_stream([data], max_bytes=max_bytes, key=key)

    def put_checked(
        self,
        pieces: Sequence[bytes | memoryview],
        check: Callable[[memoryview], T],
        *,
        max_bytes: int | None = None,
        defer_sync: bool = False,
    ) -> tuple[StoredObject, T]:
        """Store an object held in memory as ``pieces`` only if ``check`` accepts the
        whole of it: whatever ``check`` raises propagates and nothing is stored.
        Returns the stored object and what ``check`` returned. ``check`` must not
        keep the view it is given.

        With ``defer_sync`` the object's bytes are durable when this returns but its
        name may not survive a power cut until ``sync`` is called with its key: a
        caller storing many objects syncs them together before recording any."""
        data = b"".join(pieces)
        checked = check(memoryview(data))
        return self.put_bytes(data, max_bytes=max_bytes), checked

    def sync(self, keys: Iterable[str]) -> None:
        """Make objects put with ``defer_sync`` durable (a no-op where every put
        already is)."""
        return None

    @abstractmethod
    def open(self, key: str) -> BinaryIO:
        """The object for reading (binary, seekable); raises ObjectNotFound."""

    def read_bytes(self, key: str) -> bytes:
        with self.open(key) as handle:
            return handle.read()

    @abstractmethod
    def exists(self, key: str) -> bool: ...

    @abstractmethod
    def delete(self, key: str) -> None:
        """Remove the object; deleting a missing object is not an error."""

    @abstractmethod
    def size(self, key: str) -> int:
        """Size in bytes; raises ObjectNotFound."""

    @contextlib.contextmanager
    def prefetch(self, keys: Iterable[str]) -> Iterator[Callable[[str], bytes]]:
        """A reader of the objects' bytes for a block that reads ``keys`` one after
        another; stores where each read is a network round trip start them all at
        once. Here (a local read is cheap) it reads on demand."""
        yield self.read_bytes

    def open_range(self, key: str, start: int, length: int) -> bytes:
        """Up to ``length`` bytes from offset ``start`` (fewer at the end of the object);
        raises ObjectNotFound."""
        if start < 0 or length < 0:
            raise ValueError("a range starts and runs at zero or more bytes")
        with self.open(key) as handle:
            handle.seek(start)
            return handle.read(length)

    def fetch_to(self, key: str, target: Path) -> Path:
        """Copy the object into the new file ``target`` (written beside it under another
        name, then renamed), for code that needs a file of its own; returns ``target``."""
        partial = target.with_name(f".{target.name}.part")
        try:
            self._download(key, partial)
            partial.replace(target)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
        return target

    def _download(self, key: str, path: Path) -> None:
        """Write the object into the new file ``path`` (for ``fetch_to``)."""
        with self.open(key) as src, path.open("wb") as dst:
            shutil.copyfileobj(src, dst, CHUNK_SIZE)

    @contextlib.contextmanager
    def materialise(self, key: str) -> Iterator[Path]:
        """A file holding the object, to read only, for as long as the block runs: the
        store's own file where it has one, else a private copy removed afterwards."""
        path = self.local_path(key)
        if path is not None:
            yield path
            return
        with tempfile.TemporaryDirectory(prefix="seagrass-object-", dir=self.scratch_dir) as tmp:
            yield self.fetch_to(key, Path(tmp) / key)

    def clean_temp(self, older_than_s: float = 3600.0) -> int:
        """Remove what writers that crashed left behind (temporary files, temporary
        objects, unfinished uploads) older than ``older_than_s``; returns how many."""
        return 0

    def local_path(self, key: str) -> Path | None:
        """A filesystem path to the object when the store has one (for sendfile and
        fast decoding), else None. Also None when the object does not exist."""
        return None

    def iter_keys(self) -> Iterator[str]:
        """Every stored object's key (no temporary ones), in no particular order: for
        backups (what a backup store holds already) and restores (is the store empty)."""
        raise NotImplementedError(f"{type(self).__name__} cannot list its objects")
