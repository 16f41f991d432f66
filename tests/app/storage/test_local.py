"""Local content-addressed storage: atomic writes, dedup, size limit, key validation."""

from __future__ import annotations

import errno
import hashlib
import io
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.config import Settings
from app.storage import (
    InvalidKey,
    LocalStorage,
    ObjectNotFound,
    ObjectTooLarge,
    StoredObject,
    get_storage,
)


@pytest.fixture
def storage(tmp_path: Path) -> LocalStorage:
    return LocalStorage(tmp_path / "files")


def _files(storage: LocalStorage) -> list[Path]:
    return sorted(p for p in storage.root.rglob("*") if p.is_file())


def test_put_bytes_is_content_addressed_and_sharded(storage: LocalStorage) -> None:
    data = b"seagrass" * 1000
    stored = storage.put_bytes(data)
    key = hashlib.sha256(data).hexdigest()
    assert stored == StoredObject(key=key, size=len(data))
    path = storage.root / key[:2] / key[2:4] / key
    assert path.read_bytes() == data
    assert storage.local_path(key) == path
    assert storage.exists(key)
    assert storage.size(key) == len(data)
    assert storage.read_bytes(key) == data
    with storage.open(key) as handle:
        assert handle.read(8) == b"seagrass"


def test_identical_content_is_stored_once(storage: LocalStorage) -> None:
    first = storage.put_bytes(b"x" * 5000)
    second = storage.put_stream(io.BytesIO(b"x" * 5000))
    third = storage.put_stream([b"x" * 2500, b"x" * 2500])
    assert first == second == third
    assert len(_files(storage)) == 1
    assert list(storage.temp_dir.iterdir()) == []


def test_failed_stream_leaves_nothing(storage: LocalStorage) -> None:
    def broken() -> Iterator[bytes]:
        yield b"a" * 1000
        raise ConnectionError("client went away")

    with pytest.raises(ConnectionError):
        storage.put_stream(broken())
    assert _files(storage) == []


def test_object_is_invisible_until_committed(storage: LocalStorage) -> None:
    data = b"partial-then-whole"
    key = hashlib.sha256(data).hexdigest()
    with storage.open_writer() as writer:
        writer.write(data[:7])
        assert not storage.exists(key)
        assert storage.local_path(key) is None
        writer.write(data[7:])
        assert not storage.exists(key)
        assert writer.commit().key == key
    assert storage.read_bytes(key) == data
    assert list(storage.temp_dir.iterdir()) == []


def test_writer_left_without_commit_is_dropped(storage: LocalStorage) -> None:
    with storage.open_writer() as writer:
        writer.write(b"abandoned")
    assert _files(storage) == []


def test_two_gigabyte_stream_is_cut_off_without_filling_the_disk(
    storage: LocalStorage,
) -> None:
    chunk = b"\0" * (1024 * 1024)
    pulled = 0

    def endless() -> Iterator[bytes]:
        nonlocal pulled
        for _ in range(2048):  # 2 GiB if anyone read it all
            pulled += 1
            yield chunk

    free_before = shutil.disk_usage(storage.root).free
    with pytest.raises(ObjectTooLarge) as excinfo:
        storage.put_stream(endless(), max_bytes=3 * 1024 * 1024)
    assert excinfo.value.limit == 3 * 1024 * 1024
    assert "larger than the limit" in str(excinfo.value)
    assert pulled == 4  # stopped at the first chunk past the limit
    assert _files(storage) == []
    # Other processes write too; what matters is that ~2 GB did not appear.
    assert shutil.disk_usage(storage.root).free > free_before - 512 * 1024 * 1024


def test_exactly_max_bytes_is_accepted(storage: LocalStorage) -> None:
    stored = storage.put_bytes(b"y" * 100, max_bytes=100)
    assert stored.size == 100
    with pytest.raises(ObjectTooLarge):
        storage.put_bytes(b"y" * 101, max_bytes=100)


@pytest.mark.parametrize(
    "key",
    [
        "../../etc/passwd",
        "ab/cd/" + "a" * 58,
        "a" * 63,
        "a" * 65,
        "A" * 64,
        "g" * 64,
        "a" * 63 + "\0",
        "..",
        "",
        "/" + "a" * 63,
    ],
)
def test_traversal_and_malformed_keys_are_refused(storage: LocalStorage, key: str) -> None:
    for call in (storage.open, storage.exists, storage.delete, storage.size, storage.local_path):
        with pytest.raises(InvalidKey):
            call(key)
    with pytest.raises(InvalidKey):
        storage.put_bytes(b"data", key=key)
    assert _files(storage) == []


def test_missing_objects(storage: LocalStorage) -> None:
    key = "0" * 64
    assert not storage.exists(key)
    assert storage.local_path(key) is None
    with pytest.raises(ObjectNotFound):
        storage.open(key)
    with pytest.raises(ObjectNotFound):
        storage.size(key)
    storage.delete(key)  # no error


def test_delete_removes_object(storage: LocalStorage) -> None:
    stored = storage.put_bytes(b"to delete")
    storage.delete(stored.key)
    assert not storage.exists(stored.key)


def test_fixed_key_put_replaces_atomically(storage: LocalStorage) -> None:
    key = "ab" * 32
    storage.put_bytes(b"first", key=key)
    storage.put_bytes(b"second", key=key)
    assert storage.read_bytes(key) == b"second"
    assert len(_files(storage)) == 1


def test_clean_temp_sweeps_stale_files(storage: LocalStorage) -> None:
    stray = storage.temp_dir / "put-crashed"
    stray.write_bytes(b"half")
    assert storage.clean_temp(older_than_s=3600) == 0
    assert storage.clean_temp(older_than_s=-1) == 1
    assert not stray.exists()


def test_get_storage_uses_settings_dir(tmp_path: Path) -> None:
    storage = get_storage(Settings(storage_dir=tmp_path / "store"))
    stored = storage.put_bytes(b"hello")
    assert storage.local_path(stored.key) is not None
    assert (tmp_path / "store").is_dir()


def test_without_directory_fsync_objects_are_still_stored(tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path / "fast", fsync_directories=False)
    stored = storage.put_bytes(b"quick")
    assert storage.read_bytes(stored.key) == b"quick"


def test_deferred_sync_syncs_each_folder_once_when_asked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[Path] = []
    monkeypatch.setattr("app.storage.local._fsync_dir", synced.append)
    storage = LocalStorage(tmp_path / "files")
    immediate, _ = storage.put_checked([b"synced at once"], len)
    assert synced == [storage.path_for(immediate.key).parent]
    synced.clear()
    later = [
        storage.put_checked([f"later {i}".encode()], len, defer_sync=True)[0] for i in range(3)
    ]
    assert synced == []  # the bytes are fsynced, the folders wait for sync()
    assert all(storage.read_bytes(s.key) == f"later {i}".encode() for i, s in enumerate(later))
    storage.sync([s.key for s in later] + [later[0].key])
    assert sorted(synced) == sorted({storage.path_for(s.key).parent for s in later})


def test_sync_without_directory_fsync_does_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[Path] = []
    monkeypatch.setattr("app.storage.local._fsync_dir", synced.append)
    storage = LocalStorage(tmp_path / "fast", fsync_directories=False)
    stored, _ = storage.put_checked([b"quick"], len, defer_sync=True)
    storage.sync([stored.key])
    assert synced == [] and storage.read_bytes(stored.key) == b"quick"


def test_sync_refuses_malformed_keys(storage: LocalStorage) -> None:
    with pytest.raises(InvalidKey):
        storage.sync(["../../etc/passwd"])


SIZES = [0, 1, 4095, 4096, 4097, 9 * 1024 * 1024 + 17]


def test_put_bytes_stores_what_put_stream_stores(tmp_path: Path) -> None:
    whole = LocalStorage(tmp_path / "whole")
    streamed = LocalStorage(tmp_path / "streamed")
    for size in SIZES:
        data = os.urandom(size)
        stored = whole.put_bytes(data)
        assert stored == streamed.put_stream([data[:7], data[7:]])
        assert stored.key == hashlib.sha256(data).hexdigest()
        assert whole.read_bytes(stored.key) == data
        assert os.stat(whole.path_for(stored.key)).st_mode & 0o777 == 0o644
    assert list(whole.temp_dir.iterdir()) == []


def test_a_failed_put_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    storage = LocalStorage(tmp_path / "files")

    def broken_fsync(fd: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr("app.storage.local.os.fsync", broken_fsync)
    with pytest.raises(OSError):
        storage.put_bytes(os.urandom(8192))
    assert list(storage.temp_dir.iterdir()) == []
    assert [p for p in storage.root.rglob("*") if p.is_file()] == []


def test_settings_reach_the_store(tmp_path: Path) -> None:
    storage = get_storage(Settings(storage_dir=tmp_path / "s", storage_fsync_directories=False))
    assert isinstance(storage, LocalStorage)
    assert storage.fsync_directories is False


def test_put_checked_stores_only_what_its_check_accepts(tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path / "files")
    pieces = [os.urandom(3000), memoryview(os.urandom(9000))]
    whole = bytes(pieces[0]) + bytes(pieces[1])
    seen: list[bytes] = []

    def accept(view: memoryview) -> int:
        seen.append(bytes(view))
        return len(view)

    stored, checked = storage.put_checked(pieces, accept)
    assert seen == [whole] and checked == len(whole)
    assert storage.read_bytes(stored.key) == whole

    def refuse(view: memoryview) -> None:
        raise ValueError("not an image")

    with pytest.raises(ValueError, match="not an image"):
        storage.put_checked([os.urandom(5000)], refuse)
    assert [p for p in storage.root.rglob("*") if p.is_file()] == [storage.path_for(stored.key)]
    with pytest.raises(ObjectTooLarge):
        storage.put_checked(pieces, accept, max_bytes=len(whole) - 1)
