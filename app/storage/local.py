"""Objects as files under one folder, sharded ``ab/cd/abcdef...`` by key.

Writes go to a temporary file in the same filesystem, are fsynced, then renamed into
place with ``os.replace``, so a reader never sees a partial object and a crash leaves
at most a stray temporary file (swept by ``clean_temp``).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import BinaryIO, TypeVar

from app.storage.base import (
    LimitedWriter,
    ObjectNotFound,
    ObjectTooLarge,
    ObjectWriter,
    Storage,
    StoredObject,
    disk_full_as_storage_full,
    is_key,
    validate_key,
)

TEMP_DIR_NAME = ".tmp"
# Folder syncs issued together by ``sync`` (an upload batch is at most 32 files).
SYNC_THREADS = 8
T = TypeVar("T")


def _accept(view: memoryview) -> None:
    return None


def _write_all(fd: int, data: memoryview) -> None:
    while data:
        written = os.write(fd, data)
        if written <= 0:
            raise OSError(errno.EIO, "write made no progress")
        data = data[written:]


def _fsync_dir(path: Path) -> None:
    # Makes the rename itself durable; not every platform can open a directory.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class _LocalWriter(LimitedWriter):
    def __init__(self, storage: LocalStorage, max_bytes: int | None, key: str | None) -> None:
        super().__init__(max_bytes, key)
        self._storage = storage
        with disk_full_as_storage_full():
            fd, name = tempfile.mkstemp(dir=storage.temp_dir, prefix="put-")
        self._path: Path | None = Path(name)
        self._file: BinaryIO | None = os.fdopen(fd, "wb")

    def _is_closed(self) -> bool:
        return self._file is None

    def _keep(self, chunk: bytes | memoryview) -> None:
        assert self._file is not None
        try:
            with disk_full_as_storage_full():
                self._file.write(chunk)
        except BaseException:
            self.abort()
            raise

    def written(self) -> bytes:
        if self._file is None or self._path is None:
            raise ValueError("writer is closed")
        self._file.flush()
        return self._path.read_bytes()

    def commit(self) -> StoredObject:
        if self._file is None or self._path is None:
            raise ValueError("writer is closed")
        key = self._key or self._hash.hexdigest()
        try:
            with disk_full_as_storage_full():
                self._file.flush()
                if self._key is None and self._storage.exists(key):
                    # Same content is already there: keep the existing file.
                    self.abort()
                    return StoredObject(key=key, size=self._size)
                os.fsync(self._file.fileno())
                self._file.close()
                self._file = None
                self._storage.install(self._path, key)
                self._path = None
        except BaseException:
            self.abort()
            raise
        return StoredObject(key=key, size=self._size)

    def abort(self) -> None:
        if self._file is not None:
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None
        if self._path is not None:
            with contextlib.suppress(FileNotFoundError):
                self._path.unlink()
            self._path = None


class LocalStorage(Storage):
    """A content-addressed store in a local folder."""

    def __init__(self, root: str | Path, *, fsync_directories: bool = True) -> None:
        """``fsync_directories`` also syncs the folder after each rename, so a stored
        object survives a power cut as soon as ``put`` returns, or, put with
        ``defer_sync``, once ``sync`` returns (a sync costs about as much as the file's
        own fsync; turn it off only where the filesystem journals renames in order
        with data, or losing the last few uploads on a crash is acceptable)."""
        self.root = Path(root).resolve()
        self.fsync_directories = fsync_directories
        self.temp_dir = self.root / TEMP_DIR_NAME
        self.temp_dir.mkdir(parents=True, exist_ok=True)
        self._sync_pool: ThreadPoolExecutor | None = None  # started by the first sync
        self._sync_pool_lock = threading.Lock()

    def install(self, temp_path: Path, key: str, *, sync_directory: bool = True) -> None:
        """Move a complete, fsynced temporary file into place as ``key``, atomically
        (its folder synced unless the caller does that later, see ``sync``)."""
        target = self.path_for(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(temp_path, 0o644)
        os.replace(temp_path, target)
        if self.fsync_directories and sync_directory:
            _fsync_dir(target.parent)

    def sync(self, keys: Iterable[str]) -> None:
        """Sync the folders of ``keys``, all at once: a journalling filesystem commits
        their renames in one transaction and the disk merges the flushes that arrive
        together, so a batch costs about one sync (one after another, each its own)."""
        if not self.fsync_directories:
            return
        folders = sorted({self.path_for(key).parent for key in keys})
        with self._sync_pool_lock:
            if self._sync_pool is None:
                self._sync_pool = ThreadPoolExecutor(SYNC_THREADS, "storage-sync")
            pool = self._sync_pool
        for done in [pool.submit(_fsync_dir, folder) for folder in folders]:
            done.result()

    def put_checked(
        self,
        pieces: Sequence[bytes | memoryview],
        check: Callable[[memoryview], T],
        *,
        max_bytes: int | None = None,
        defer_sync: bool = False,
    ) -> tuple[StoredObject, T]:
        """As the base method, writing the checked bytes straight from memory."""
        size = sum(map(len, pieces))
        if max_bytes is not None and size > max_bytes:
            raise ObjectTooLarge(max_bytes)
        view = memoryview(pieces[0] if len(pieces) == 1 else b"".join(pieces))
        checked = check(view)
        key = hashlib.sha256(view).hexdigest()
        if not self.exists(key):
            self._write_new(view, key, sync_directory=not defer_sync)
        return StoredObject(key=key, size=size), checked

    def put_bytes(
        self, data: bytes, *, max_bytes: int | None = None, key: str | None = None
    ) -> StoredObject:
        if key is None:
            return self.put_checked([data], _accept, max_bytes=max_bytes)[0]
        # A fixed key (a derivative) replaces whatever is there.
        if max_bytes is not None and len(data) > max_bytes:
            raise ObjectTooLarge(max_bytes)
        validate_key(key)
        self._write_new(memoryview(data), key)
        return StoredObject(key=key, size=len(data))

    def _write_new(self, data: memoryview, key: str, *, sync_directory: bool = True) -> None:
        with disk_full_as_storage_full():
            fd, name = tempfile.mkstemp(dir=self.temp_dir, prefix="put-")
        try:
            with disk_full_as_storage_full():
                try:
                    _write_all(fd, data)
                    os.fsync(fd)
                finally:
                    os.close(fd)
                self.install(Path(name), key, sync_directory=sync_directory)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(name)
            raise

    def path_for(self, key: str) -> Path:
        """Where ``key`` lives (whether or not it exists); validates the key."""
        validate_key(key)
        return self.root / key[:2] / key[2:4] / key

    def open_writer(self, *, max_bytes: int | None = None, key: str | None = None) -> ObjectWriter:
        return _LocalWriter(self, max_bytes, key)

    def open(self, key: str) -> BinaryIO:
        try:
            return self.path_for(key).open("rb")
        except FileNotFoundError as exc:
            raise ObjectNotFound(f"no stored object {key}") from exc

    def exists(self, key: str) -> bool:
        return self.path_for(key).is_file()

    def delete(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path_for(key).unlink()

    def size(self, key: str) -> int:
        try:
            return self.path_for(key).stat().st_size
        except FileNotFoundError as exc:
            raise ObjectNotFound(f"no stored object {key}") from exc

    def local_path(self, key: str) -> Path | None:
        path = self.path_for(key)
        return path if path.is_file() else None

    def iter_keys(self) -> Iterator[str]:
        for shard in sorted(self.root.glob("[0-9a-f][0-9a-f]/[0-9a-f][0-9a-f]")):
            for path in shard.iterdir():
                if is_key(path.name) and path.name[:4] == shard.parent.name + shard.name:
                    yield path.name

    def clean_temp(self, older_than_s: float = 3600.0) -> int:
        """Remove temporary files left by crashed writers; returns how many."""
        cutoff = time.time() - older_than_s
        removed = 0
        for path in self.temp_dir.iterdir():
            with contextlib.suppress(FileNotFoundError):
                if path.stat().st_mtime < cutoff:
                    path.unlink()
                    removed += 1
        return removed
