"""Objects in an S3-compatible bucket (AWS S3, MinIO, Ceph RGW, ...), under one prefix.

Writes are streamed: each chunk is hashed as it arrives and sent in multipart parts to
a temporary key under ``<prefix>/.tmp/``; only once the whole stream is in and its
SHA-256 known is the object copied to its final key ``<prefix>/<ab>/<sha256>`` and the
temporary one deleted. Objects smaller than one part skip the temporary key: a single
PUT is atomic in S3, and it carries the SHA-256 for servers that check checksums (AWS
S3, MinIO) to refuse bytes damaged on the way. So a final key never names half an
object, and a crashed writer leaves at most a temporary key or an unfinished multipart
upload (swept by ``clean_temp``, or a bucket lifecycle rule).

Reads are streamed with ranged GETs: a reader fetches a window that grows while it
reads on, so decoding an image header costs one small request and a whole-file read a
few large ones. Credentials, region and endpoint follow boto3's usual chain (the
``AWS_*`` variables, ``~/.aws``, instance roles) unless the settings name them.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import hashlib
import io
import os
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, BinaryIO, TypeVar, cast

import boto3
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import ClientError

from app.storage.base import (
    LimitedWriter,
    ObjectNotFound,
    ObjectTooLarge,
    ObjectWriter,
    Storage,
    StorageError,
    StoredObject,
    is_key,
    validate_key,
)

# S3 needs every part but the last to be at least 5 MiB.
MIN_PART_SIZE = 5 * 1024 * 1024
DEFAULT_PART_SIZE = 8 * 1024 * 1024
# A reader's first ranged GET, doubled for each window read through, up to the max.
FIRST_WINDOW = 256 * 1024
MAX_WINDOW = 64 * 1024 * 1024
# Objects fetched at once by ``prefetch`` (a predict batch's photos).
PREFETCH_THREADS = 8
TEMP_PREFIX = ".tmp"
T = TypeVar("T")
# InvalidRange: a range past the end, which only an object changed under a reader gives.
_MISSING = {"404", "NoSuchKey", "NotFound", "InvalidRange"}


@contextlib.contextmanager
def _not_found_as_missing(key: str) -> Iterator[None]:
    """A request's "no such key" raised as ObjectNotFound."""
    try:
        yield
    except ClientError as exc:
        if str(exc.response.get("Error", {}).get("Code")) in _MISSING:
            raise ObjectNotFound(f"no stored object {key}") from exc
        raise


def _b64(digest: bytes) -> str:
    return base64.b64encode(digest).decode()


def parse_s3_url(url: str) -> tuple[str, str]:
    """(bucket, prefix) of ``s3://bucket/some/prefix``; the prefix has no slashes at its
    ends and may be empty."""
    if not url.startswith("s3://"):
        raise ValueError(f"storage URL {url!r} does not start with s3://")
    bucket, _, prefix = url[len("s3://") :].partition("/")
    if not bucket:
        raise ValueError(f"storage URL {url!r} names no bucket")
    return bucket, prefix.strip("/")


@functools.lru_cache(maxsize=8)
def _client(
    pid: int,
    endpoint_url: str | None,
    region: str | None,
    access_key_id: str | None,
    secret_access_key: str | None,
) -> Any:
    """One client per configuration and process: clients are thread-safe, cost tens of
    milliseconds to make, and each keeps its own connection pool (which must not be
    shared with a forked child, hence the process id in the cache key)."""
    return boto3.session.Session().client(
        "s3",
        endpoint_url=endpoint_url or None,
        region_name=region or None,
        aws_access_key_id=access_key_id or None,
        aws_secret_access_key=secret_access_key or None,
        config=Config(
            retries={"max_attempts": 5, "mode": "standard"},
            max_pool_connections=32,
            # Checksums only where this code asks for them: not every S3-compatible
            # server understands the newer default trailers.
            request_checksum_calculation="when_required",
            response_checksum_validation="when_required",
        ),
    )


class _S3Writer(LimitedWriter):
    def __init__(self, storage: S3Storage, max_bytes: int | None, key: str | None) -> None:
        super().__init__(max_bytes, key)
        self._storage = storage
        self._part = bytearray()
        # Everything written, for ``written()`` (the upload check reads it back) and so
        # that nothing needs re-reading from the bucket; deleted when the writer closes.
        self._spool: BinaryIO | None = cast(
            BinaryIO,
            tempfile.TemporaryFile(prefix="s3-put-", dir=storage.scratch_dir),  # noqa: SIM115
        )
        self._temp_key: str | None = None
        self._upload_id: str | None = None
        self._parts: list[dict[str, Any]] = []

    def _is_closed(self) -> bool:
        return self._spool is None

    def _keep(self, chunk: bytes | memoryview) -> None:
        assert self._spool is not None
        self._spool.write(chunk)
        self._part += chunk
        if len(self._part) >= self._storage.part_size:
            try:
                self._send_part()
            except BaseException:
                self.abort()
                raise

    def _send_part(self) -> None:
        client, bucket = self._storage.client, self._storage.bucket
        if self._upload_id is None:
            self._temp_key = self._storage.temp_key()
            started = client.create_multipart_upload(Bucket=bucket, Key=self._temp_key)
            self._upload_id = started["UploadId"]
        body = bytes(self._part)
        number = len(self._parts) + 1
        sent = client.upload_part(
            Bucket=bucket,
            Key=self._temp_key,
            UploadId=self._upload_id,
            PartNumber=number,
            Body=body,
            ContentMD5=_b64(hashlib.md5(body, usedforsecurity=False).digest()),
        )
        self._parts.append({"PartNumber": number, "ETag": sent["ETag"]})
        self._part = bytearray()

    def written(self) -> bytes:
        if self._spool is None:
            raise ValueError("writer is closed")
        self._spool.seek(0)
        data = self._spool.read()
        self._spool.seek(0, io.SEEK_END)
        return data

    def commit(self) -> StoredObject:
        if self._spool is None:
            raise ValueError("writer is closed")
        digest = self._hash.digest()
        key = self._key or digest.hex()
        stored = StoredObject(key=key, size=self._size)
        try:
            if self._key is None and self._storage.exists(key):
                return stored  # same content is already there
            if self._upload_id is None:
                self._storage.put_whole(key, bytes(self._part), digest)
            else:
                if self._part or not self._parts:
                    self._send_part()
                self._finish_multipart()
                self._storage.promote(cast(str, self._temp_key), key, self._size)
                self._temp_key = None
        finally:
            self.abort()
        return stored

    def _finish_multipart(self) -> None:
        self._storage.client.complete_multipart_upload(
            Bucket=self._storage.bucket,
            Key=self._temp_key,
            UploadId=self._upload_id,
            MultipartUpload={"Parts": self._parts},
        )
        self._upload_id = None

    def abort(self) -> None:
        if self._spool is not None:
            with contextlib.suppress(OSError):
                self._spool.close()
            self._spool = None
        self._part = bytearray()
        client, bucket = self._storage.client, self._storage.bucket
        if self._upload_id is not None:
            with contextlib.suppress(ClientError):
                client.abort_multipart_upload(
                    Bucket=bucket, Key=self._temp_key, UploadId=self._upload_id
                )
            self._upload_id = None
        if self._temp_key is not None:
            with contextlib.suppress(ClientError):
                client.delete_object(Bucket=bucket, Key=self._temp_key)
            self._temp_key = None


class _RangedReader(io.RawIOBase):
    """A seekable raw stream over one object, read through ranged GETs."""

    def __init__(self, storage: S3Storage, name: str, size: int) -> None:
        self._storage = storage
        self._name = name
        self._size = size
        self._position = 0
        self._body: Any = None
        self._body_end = 0
        self._window = FIRST_WINDOW

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._position

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._position, io.SEEK_END: self._size}[whence]
        target = max(0, base + offset)
        if target != self._position:
            self._drop_body()
            self._window = FIRST_WINDOW
            self._position = target
        return self._position

    def _drop_body(self) -> None:
        if self._body is not None:
            self._body.close()
            self._body = None

    def readinto(self, buffer: Any) -> int:
        if self._position >= self._size or len(buffer) == 0:
            return 0
        if self._body is None or self._position >= self._body_end:
            self._drop_body()
            end = min(self._size, self._position + max(self._window, len(buffer)))
            self._body = self._storage.get_range(self._name, self._position, end)
            self._body_end = end
            self._window = min(MAX_WINDOW, self._window * 2)
        want = min(len(buffer), self._body_end - self._position)
        data = self._body.read(want)
        if not data:
            raise StorageError(f"{self._name}: the object ended early (changed while read?)")
        view = memoryview(buffer).cast("B")
        view[: len(data)] = data
        self._position += len(data)
        return len(data)

    def close(self) -> None:
        self._drop_body()
        super().close()


class S3Storage(Storage):
    """A content-addressed store in an S3-compatible bucket."""

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        *,
        endpoint_url: str | None = None,
        region: str | None = None,
        access_key_id: str | None = None,
        secret_access_key: str | None = None,
        part_size: int = DEFAULT_PART_SIZE,
        scratch_dir: Path | None = None,
        client: Any = None,
    ) -> None:
        """None for endpoint, region or credentials leaves them to boto3's own lookup.
        ``scratch_dir`` holds write spools and downloaded copies (the system temp
        folder when None)."""
        if part_size < MIN_PART_SIZE:
            raise ValueError(f"part_size must be at least {MIN_PART_SIZE} bytes (S3's minimum)")
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.part_size = part_size
        self.scratch_dir = scratch_dir
        if scratch_dir is not None:
            scratch_dir.mkdir(parents=True, exist_ok=True)
        self.client = client or _client(
            os.getpid(), endpoint_url, region, access_key_id, secret_access_key
        )
        self._transfer = TransferConfig(
            multipart_threshold=part_size, multipart_chunksize=part_size, use_threads=True
        )

    # --- names -----------------------------------------------------------------

    def _join(self, name: str) -> str:
        return f"{self.prefix}/{name}" if self.prefix else name

    def object_name(self, key: str) -> str:
        """The bucket key that holds ``key`` (validated)."""
        validate_key(key)
        return self._join(f"{key[:2]}/{key}")

    def temp_key(self) -> str:
        """A fresh temporary key; its name starts with the time it was made, so that
        ``clean_temp`` can tell a crashed writer's from a live one whatever dates the
        server reports for unfinished uploads."""
        return self._join(f"{TEMP_PREFIX}/{time.time_ns()}-{uuid.uuid4().hex}")

    # --- writes ----------------------------------------------------------------

    def open_writer(self, *, max_bytes: int | None = None, key: str | None = None) -> ObjectWriter:
        return _S3Writer(self, max_bytes, key)

    def put_checked(
        self,
        pieces: Sequence[bytes | memoryview],
        check: Callable[[memoryview], T],
        *,
        max_bytes: int | None = None,
        defer_sync: bool = False,
    ) -> tuple[StoredObject, T]:
        """As the base method; every put is durable once S3 answers, so ``defer_sync``
        changes nothing."""
        size = sum(map(len, pieces))
        if max_bytes is not None and size > max_bytes:
            raise ObjectTooLarge(max_bytes)
        data = b"".join(pieces)
        checked = check(memoryview(data))
        return self._put_held(data, None), checked

    def put_bytes(
        self, data: bytes, *, max_bytes: int | None = None, key: str | None = None
    ) -> StoredObject:
        if max_bytes is not None and len(data) > max_bytes:
            raise ObjectTooLarge(max_bytes)
        return self._put_held(data, key)

    def _put_held(self, data: bytes, key: str | None) -> StoredObject:
        """Store an object already in memory: one PUT when it fits a part (no spool
        file, no temporary key), else the streamed multipart path."""
        if len(data) >= self.part_size:
            return self.put_stream([data], key=key)
        digest = hashlib.sha256(data).digest()
        final = validate_key(key) if key is not None else digest.hex()
        if key is not None or not self.exists(final):
            self.put_whole(final, data, digest)
        return StoredObject(key=final, size=len(data))

    def put_whole(self, key: str, data: bytes, digest: bytes) -> None:
        """One PUT of a whole object under its final key, atomic in S3; servers that
        check checksums refuse it when the bytes do not match the SHA-256 sent."""
        self.client.put_object(
            Bucket=self.bucket,
            Key=self.object_name(key),
            Body=data,
            ChecksumSHA256=_b64(digest),
        )

    def promote(self, temp_key: str, key: str, size: int) -> None:
        """Copy a complete temporary object to its final key, then delete it. The size
        is checked first, so a lost part can never be committed."""
        head = self.client.head_object(Bucket=self.bucket, Key=temp_key)
        if int(head["ContentLength"]) != size:
            raise StorageError(
                f"temporary object holds {head['ContentLength']} bytes, expected {size}"
            )
        self.client.copy(
            {"Bucket": self.bucket, "Key": temp_key},
            self.bucket,
            self.object_name(key),
            Config=self._transfer,
        )
        self.client.delete_object(Bucket=self.bucket, Key=temp_key)

    # --- reads -----------------------------------------------------------------

    def get_range(self, name: str, start: int, end: int) -> Any:
        """The streaming body of bytes ``start`` up to (not including) ``end``."""
        with _not_found_as_missing(name):
            response = self.client.get_object(
                Bucket=self.bucket, Key=name, Range=f"bytes={start}-{end - 1}"
            )
        return response["Body"]

    def open(self, key: str) -> BinaryIO:
        name = self.object_name(key)
        size = self.size(key)
        raw = _RangedReader(self, name, size)
        return cast(BinaryIO, io.BufferedReader(raw, buffer_size=FIRST_WINDOW))

    def read_bytes(self, key: str) -> bytes:
        with _not_found_as_missing(key):
            response = self.client.get_object(Bucket=self.bucket, Key=self.object_name(key))
        return bytes(response["Body"].read())

    @contextlib.contextmanager
    def prefetch(self, keys: Iterable[str]) -> Iterator[Callable[[str], bytes]]:
        """Every key fetched at once on PREFETCH_THREADS threads (each read would
        otherwise wait a round trip); what the block does not read is dropped."""
        with ThreadPoolExecutor(PREFETCH_THREADS, "s3-prefetch") as pool:
            pending = {key: pool.submit(self.read_bytes, key) for key in dict.fromkeys(keys)}

            def read(key: str) -> bytes:
                future = pending.pop(key, None)
                return future.result() if future is not None else self.read_bytes(key)

            try:
                yield read
            finally:
                for future in pending.values():
                    future.cancel()

    def open_range(self, key: str, start: int, length: int) -> bytes:
        if start < 0 or length < 0:
            raise ValueError("a range starts and runs at zero or more bytes")
        size = self.size(key)
        end = min(size, start + length)
        if start >= end:
            return b""
        return bytes(self.get_range(self.object_name(key), start, end).read())

    def _download(self, key: str, path: Path) -> None:
        # Parallel ranged GETs for large objects.
        with _not_found_as_missing(key):
            self.client.download_file(
                self.bucket, self.object_name(key), str(path), Config=self._transfer
            )

    def exists(self, key: str) -> bool:
        try:
            self.size(key)
        except ObjectNotFound:
            return False
        return True

    def size(self, key: str) -> int:
        with _not_found_as_missing(key):
            head = self.client.head_object(Bucket=self.bucket, Key=self.object_name(key))
        return int(head["ContentLength"])

    def delete(self, key: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self.object_name(key))

    def iter_keys(self) -> Iterator[str]:
        prefix = self._join("")
        for page in self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=prefix
        ):
            for item in page.get("Contents", []):
                shard, _, name = str(item["Key"])[len(prefix) :].partition("/")
                if is_key(name) and shard == name[:2]:
                    yield name

    # --- upkeep ----------------------------------------------------------------

    def temp_objects(self) -> list[str]:
        """Temporary keys and unfinished multipart uploads under the prefix's .tmp/."""
        prefix = self._join(f"{TEMP_PREFIX}/")
        names = [
            item["Key"]
            for page in self.client.get_paginator("list_objects_v2").paginate(
                Bucket=self.bucket, Prefix=prefix
            )
            for item in page.get("Contents", [])
        ]
        uploads = self.client.list_multipart_uploads(Bucket=self.bucket, Prefix=prefix)
        return names + [u["Key"] for u in uploads.get("Uploads", [])]

    def clean_temp(self, older_than_s: float = 3600.0) -> int:
        """Remove temporary objects and abort multipart uploads left by crashed
        writers; returns how many."""
        cutoff_ns = time.time_ns() - int(older_than_s * 1e9)
        prefix = self._join(f"{TEMP_PREFIX}/")

        def stale(name: str) -> bool:
            made, _, _ = name[len(prefix) :].partition("-")
            return not made.isdigit() or int(made) < cutoff_ns

        removed = 0
        for page in self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=prefix
        ):
            for item in page.get("Contents", []):
                if stale(item["Key"]):
                    self.client.delete_object(Bucket=self.bucket, Key=item["Key"])
                    removed += 1
        uploads = self.client.list_multipart_uploads(Bucket=self.bucket, Prefix=prefix)
        for upload in uploads.get("Uploads", []):
            if stale(upload["Key"]):
                self.client.abort_multipart_upload(
                    Bucket=self.bucket, Key=upload["Key"], UploadId=upload["UploadId"]
                )
                removed += 1
        return removed
