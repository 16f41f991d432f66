"""The storage contract, run against every store: the local folder and an S3 bucket on
a real S3 HTTP server. What services rely on: atomic commit, identical content stored
once, limits, a failed write leaving nothing, concurrent writers of the same content,
and reads (whole, streamed with seeks, ranged, copied to a file)."""

from __future__ import annotations

import hashlib
import io
import threading
import uuid
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from app.storage import (
    InvalidKey,
    LocalStorage,
    ObjectNotFound,
    ObjectTooLarge,
    S3Storage,
    Storage,
    StoredObject,
)
from app.storage.s3 import MIN_PART_SIZE
from tests.support.s3server import ACCESS_KEY, REGION, SECRET_KEY, S3Server

# Over two S3 parts, so the multipart path (temporary key, then copy) is the one taken.
LARGE = 2 * MIN_PART_SIZE + 12345


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> Storage:
    if request.param == "local":
        return LocalStorage(tmp_path / "files")
    server: S3Server = request.getfixturevalue("s3_server")
    bucket = server.make_bucket(f"contract-{uuid.uuid4().hex[:12]}")
    return S3Storage(
        bucket,
        "lab/files",
        endpoint_url=server.endpoint,
        region=REGION,
        access_key_id=ACCESS_KEY,
        secret_access_key=SECRET_KEY,
        part_size=MIN_PART_SIZE,
        scratch_dir=tmp_path / "scratch",
    )


def stored_keys(store: Storage) -> list[str]:
    """Every object under a final key (temporary ones excluded)."""
    if isinstance(store, LocalStorage):
        return sorted(
            p.name for p in store.root.rglob("*") if p.is_file() and store.temp_dir not in p.parents
        )
    assert isinstance(store, S3Storage)
    pages = store.client.get_paginator("list_objects_v2").paginate(
        Bucket=store.bucket, Prefix=f"{store.prefix}/"
    )
    names = [item["Key"] for page in pages for item in page.get("Contents", [])]
    return sorted(n.rsplit("/", 1)[1] for n in names if "/.tmp/" not in n)


def leftovers(store: Storage) -> list[str]:
    """Temporary files, temporary keys and unfinished multipart uploads."""
    if isinstance(store, LocalStorage):
        return [p.name for p in store.temp_dir.iterdir()]
    assert isinstance(store, S3Storage)
    return store.temp_objects()


def pieces(data: bytes, size: int = 1 << 20) -> Iterator[bytes]:
    for start in range(0, len(data), size):
        yield data[start : start + size]


def blob(size: int, seed: int = 0) -> bytes:
    out = bytearray()
    block = hashlib.sha256(str(seed).encode()).digest()
    while len(out) < size:
        block = hashlib.sha256(block).digest()
        out += block * 64
    return bytes(out[:size])


@pytest.mark.parametrize("size", [0, 1000, LARGE])
def test_put_is_content_addressed_and_reads_back(store: Storage, size: int) -> None:
    data = blob(size)
    stored = store.put_stream(pieces(data))
    assert stored == StoredObject(key=hashlib.sha256(data).hexdigest(), size=size)
    assert store.exists(stored.key)
    assert store.size(stored.key) == size
    assert store.read_bytes(stored.key) == data
    assert stored_keys(store) == [stored.key]
    assert leftovers(store) == []


def test_writer_commits_atomically(store: Storage) -> None:
    data = blob(LARGE, seed=1)
    key = hashlib.sha256(data).hexdigest()
    with store.open_writer() as writer:
        for piece in pieces(data):
            writer.write(piece)
            assert not store.exists(key), "a final key must never name half an object"
        assert writer.size == len(data)
        assert writer.written() == data
        assert stored_keys(store) == []
        stored = writer.commit()
    assert stored.key == key
    assert store.read_bytes(key) == data
    assert leftovers(store) == []


@pytest.mark.parametrize("size", [5000, LARGE])
def test_identical_content_is_stored_once(store: Storage, size: int) -> None:
    data = blob(size, seed=2)
    first = store.put_bytes(data)
    second = store.put_stream(io.BytesIO(data))
    third = store.put_stream(pieces(data, 777_777))
    assert first == second == third
    assert stored_keys(store) == [first.key]
    assert leftovers(store) == []


@pytest.mark.parametrize("size", [5000, LARGE])
def test_stream_past_the_limit_stores_nothing(store: Storage, size: int) -> None:
    data = blob(size, seed=3)
    with pytest.raises(ObjectTooLarge) as caught:
        store.put_stream(pieces(data, 1000 if size < 10_000 else 1 << 20), max_bytes=size - 1)
    assert caught.value.limit == size - 1
    with pytest.raises(ObjectTooLarge):
        store.put_checked([data], lambda view: None, max_bytes=size - 1)
    assert stored_keys(store) == []
    assert leftovers(store) == []
    assert store.put_bytes(data, max_bytes=size).size == size  # exactly at the limit is fine


@pytest.mark.parametrize("size", [5000, LARGE])
def test_failed_stream_leaves_nothing(store: Storage, size: int) -> None:
    data = blob(size, seed=4)

    def broken() -> Iterator[bytes]:
        yield from pieces(data[: size - 100], 1000 if size < 10_000 else 1 << 20)
        raise ConnectionError("client went away")

    with pytest.raises(ConnectionError):
        store.put_stream(broken())
    assert stored_keys(store) == []
    assert leftovers(store) == []


def test_aborted_writer_and_refused_check_leave_nothing(store: Storage) -> None:
    data = blob(LARGE, seed=5)
    writer = store.open_writer()
    for piece in pieces(data):
        writer.write(piece)
    writer.abort()
    writer.abort()  # twice is fine
    with pytest.raises(ValueError):
        writer.write(b"more")

    def refuse(view: memoryview) -> None:
        raise ValueError("not an image")

    with pytest.raises(ValueError, match="not an image"):
        store.put_checked([data[:1000], data[1000:2000]], refuse)
    assert stored_keys(store) == []
    assert leftovers(store) == []


@pytest.mark.parametrize("size", [5000, LARGE])
def test_concurrent_writers_of_the_same_content(store: Storage, size: int) -> None:
    data = blob(size, seed=6)
    start = threading.Barrier(6)

    def put(_: int) -> StoredObject:
        start.wait()
        return store.put_stream(pieces(data))

    with ThreadPoolExecutor(6) as pool:
        results = list(pool.map(put, range(6)))
    assert len(set(results)) == 1
    assert stored_keys(store) == [results[0].key]
    assert store.read_bytes(results[0].key) == data
    assert leftovers(store) == []


def test_fixed_key_replaces_the_object(store: Storage) -> None:
    key = hashlib.sha256(b"a derivative's name").hexdigest()
    store.put_bytes(b"first rendering", key=key)
    store.put_stream(pieces(b"second rendering", 4), key=key)
    assert store.read_bytes(key) == b"second rendering"
    assert stored_keys(store) == [key]


def test_streamed_and_ranged_reads(store: Storage) -> None:
    data = blob(LARGE, seed=7)
    key = store.put_bytes(data).key
    with store.open(key) as handle:
        assert handle.read(10) == data[:10]
        handle.seek(LARGE - 5)
        assert handle.read() == data[-5:]
        handle.seek(MIN_PART_SIZE - 3)
        assert handle.read(6) == data[MIN_PART_SIZE - 3 : MIN_PART_SIZE + 3]
        handle.seek(0)
        assert hashlib.sha256(handle.read()).hexdigest() == key
    assert store.open_range(key, 1000, 50) == data[1000:1050]
    assert store.open_range(key, LARGE - 10, 100) == data[-10:]
    assert store.open_range(key, LARGE + 10, 100) == b""
    with pytest.raises(ValueError):
        store.open_range(key, -1, 10)


def test_fetch_to_and_materialise(store: Storage, tmp_path: Path) -> None:
    data = blob(LARGE, seed=8)
    key = store.put_bytes(data).key
    target = store.fetch_to(key, tmp_path / "copy.bin")
    assert target.read_bytes() == data
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".copy")] == []
    with store.materialise(key) as path:
        assert path.read_bytes() == data
    if store.local_path(key) is None:
        assert not path.exists(), "a private copy is removed after the block"


def test_missing_objects_and_bad_keys(store: Storage, tmp_path: Path) -> None:
    missing = "f" * 64
    assert not store.exists(missing)
    for call in (
        lambda: store.open(missing),
        lambda: store.read_bytes(missing),
        lambda: store.size(missing),
        lambda: store.open_range(missing, 0, 10),
        lambda: store.fetch_to(missing, tmp_path / "x"),
    ):
        with pytest.raises(ObjectNotFound):
            call()
    assert not (tmp_path / "x").exists()
    assert list(tmp_path.glob(".x*")) == []
    store.delete(missing)  # deleting a missing object is fine
    for bad in ("../etc/passwd", "A" * 64, "ab" * 31, "", "a/" + "b" * 62):
        with pytest.raises(InvalidKey):
            store.exists(bad)
        with pytest.raises(InvalidKey):
            store.put_bytes(b"x", key=bad)


def test_delete(store: Storage) -> None:
    key = store.put_bytes(b"to be removed").key
    store.delete(key)
    assert not store.exists(key)
    assert stored_keys(store) == []


def test_settings_choose_the_store(tmp_path: Path, s3_server: S3Server) -> None:
    from pydantic import ValidationError

    from app.config import Settings
    from app.storage import get_storage, scratch_root

    local = Settings(storage_dir=tmp_path / "files")
    assert isinstance(get_storage(local), LocalStorage)
    assert scratch_root(local) == (tmp_path / "tmp").resolve()
    remote = Settings(
        storage_url="s3://some-bucket/lab/files/",
        s3_endpoint_url=s3_server.endpoint,
        scratch_dir=tmp_path / "scratch",
    )
    store = get_storage(remote)
    assert isinstance(store, S3Storage)
    assert (store.bucket, store.prefix) == ("some-bucket", "lab/files")
    assert store.scratch_dir == (tmp_path / "scratch").resolve()
    for bad in ("/var/files", "s3://", "http://bucket/prefix"):
        with pytest.raises((ValidationError, ValueError)):
            get_storage(Settings(storage_url=bad))
    with pytest.raises(ValidationError):
        Settings(s3_part_size=1024)


def test_clean_temp_sweeps_what_a_crashed_writer_left(store: Storage) -> None:
    data = blob(LARGE, seed=9)
    crashed = store.open_writer()
    for piece in pieces(data):
        crashed.write(piece)  # and then the process "dies": no commit, no abort
    assert leftovers(store), "a writer mid-stream keeps its bytes somewhere temporary"
    assert stored_keys(store) == []
    assert store.clean_temp(older_than_s=3600) == 0  # too recent to be a crash's
    assert store.clean_temp(older_than_s=-1) >= 1
    assert leftovers(store) == []
    assert stored_keys(store) == []
    crashed.abort()  # the late abort of a swept writer is harmless


def test_prefetch_reads_each_key_and_reports_a_missing_one_when_read(store: Storage) -> None:
    blobs = [blob(3000 + i, seed=10 + i) for i in range(12)]
    keys = [store.put_bytes(b).key for b in blobs]
    missing = "e" * 64
    with store.prefetch([*keys, missing, keys[0]]) as read:
        assert [read(k) for k in keys] == blobs
        assert read(keys[0]) == blobs[0]  # again: read once more, not from a spent future
        with pytest.raises(ObjectNotFound):
            read(missing)
    with store.prefetch(keys) as read:  # leaving early drops what was not read
        assert read(keys[3]) == blobs[3]


def test_iter_keys_lists_every_object_and_no_temporary_one(store: Storage) -> None:
    keys = {store.put_bytes(f"object {n}".encode()).key for n in range(3)}
    keys.add(store.put_bytes(b"derived", key="ab" * 32).key)
    with store.open_writer() as unfinished:
        unfinished.write(b"still arriving")
        assert sorted(store.iter_keys()) == sorted(keys) == stored_keys(store)
