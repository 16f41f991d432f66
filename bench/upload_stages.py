"""Where an upload's time goes, without HTTP: the upload pipeline run in-process.

    .venv/bin/python -m bench.upload_stages              # 200 files of ~2 MB, 10 per request

The multipart bodies bench/api.py sends are built up front and fed to
``UploadProcessor`` in 1 MiB chunks (what the request handler does), against a temporary
SQLite database and file store. Prints MB/s and ms per file over all, and the time per
file spent in each stage: on the check threads, assembling the file, the integrity
check, hashing, writing and the fsyncs; on the record thread, the duplicate lookup and the
database rows, several files per transaction when they are ready together (its time
includes waiting for the file's check). Then the same
integrity check against a full 1/8-scale decode, and plain SHA-256 speed, to put the
stages next to what cannot be avoided. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import collections
import functools
import hashlib
import resource
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.auth.models import User  # noqa: E402
from app.db import create_db_engine, make_sessionmaker  # noqa: E402
from app.images import upload  # noqa: E402
from app.images.upload import UploadLimits, UploadProcessor  # noqa: E402
from app.projects.models import Project  # noqa: E402
from app.storage import LocalStorage  # noqa: E402
from app.storage import local as local_storage  # noqa: E402
from bench.api import MB, _photo_jpeg, _variant, seed  # noqa: E402
from ml.imageio import load_image  # noqa: E402
from ml.integrity import inspect_image  # noqa: E402

CHUNK = 1024 * 1024


def multipart_body(blobs: list[bytes], first: int) -> tuple[bytes, bytes]:
    """(body, boundary) of one upload request, as httpx encodes it for bench/api.py."""
    files = [
        ("files", (f"f{first + i:05d}.jpg", blob, "image/jpeg")) for i, blob in enumerate(blobs)
    ]
    request = httpx.Request("POST", "http://bench/", files=files)
    body = request.read()
    return body, request.headers["content-type"].split("boundary=", 1)[1].encode()


class StageClock:
    """Seconds spent in named methods, summed (wrapping them for the run)."""

    def __init__(self) -> None:
        self.seconds: collections.Counter[str] = collections.Counter()
        self._undo: list[Callable[[], None]] = []

    def wrap(self, owner: Any, name: str, label: str) -> None:
        original = getattr(owner, name)

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            started = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - started

        setattr(owner, name, timed)
        self._undo.append(lambda: setattr(owner, name, original))

    def restore(self) -> None:
        for undo in reversed(self._undo):
            undo()


def chunks(body: bytes) -> Iterator[bytes]:
    for start in range(0, len(body), CHUNK):
        yield body[start : start + CHUNK]


def run(args: argparse.Namespace) -> None:
    work = Path(tempfile.mkdtemp(prefix="seagrass-bench-stages-"))
    try:
        measure(args, work)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)  # 400 MB of stored files per run


def measure(args: argparse.Namespace, work: Path) -> None:
    database_url = f"sqlite:///{work / 'bench.db'}"
    seeded = seed(database_url, work / "files", 10, 1)
    factory = make_sessionmaker(create_db_engine(database_url))
    store = LocalStorage(work / "files")
    base = _photo_jpeg(2 * MB, 1)
    per = args.per_request
    bodies = [
        multipart_body([_variant(base, first + i) for i in range(per)], first)
        for first in range(0, args.files, per)
    ]
    total_mb = sum(len(b) for b, _ in bodies) / MB
    clock = StageClock()
    clock.wrap(UploadProcessor, "_check_and_put", "check stage (all of it)")
    clock.wrap(local_storage, "fill", "  assembling the file in a buffer")
    clock.wrap(upload, "inspect_image", "  integrity check (ml.integrity)")
    clock.wrap(local_storage.hashlib, "sha256", "  SHA-256")
    clock.wrap(local_storage, "write_file", "  writing")
    clock.wrap(local_storage.os, "fsync", "  fsync of file and directory")
    clock.wrap(UploadProcessor, "_record", "record stage (waiting for the check, rows)")
    clock.wrap(UploadProcessor, "_record_batch", "  writing rows (lookup + insert + commit)")
    limits = UploadLimits(max_file_bytes=10**9, max_request_bytes=10**11, max_pixels=10**9)
    usage_before = resource.getrusage(resource.RUSAGE_SELF)
    started = time.perf_counter()
    try:
        for body, boundary in bodies:
            with factory() as session:
                project = session.get(Project, seeded["project_id"])
                user = session.query(User).first()
                assert project is not None and user is not None
                processor = UploadProcessor(
                    session=session,
                    storage=store,
                    project=project,
                    user=user,
                    limits=limits,
                    boundary=boundary,
                )
                result = processor.run(chunks(body))
                assert all(f.status == "stored" for f in result.files), result.files[0]
    finally:
        clock.restore()
    elapsed = time.perf_counter() - started
    usage = resource.getrusage(resource.RUSAGE_SELF)
    user_s = usage.ru_utime - usage_before.ru_utime
    system_s = usage.ru_stime - usage_before.ru_stime
    print(
        f"upload pipeline in-process: {args.files} files, {total_mb:.1f} MB in {elapsed:.2f} s = "
        f"{total_mb / elapsed:.1f} MB/s, {elapsed / args.files * 1000:.2f} ms per file "
        f"({upload.CHECK_THREADS} check threads, one record thread, at most "
        f"{upload.MAX_FILES_IN_FLIGHT} files in flight)"
    )
    print(
        f"CPU time: {user_s:.2f} s user + {system_s:.2f} s system = "
        f"{(user_s + system_s) / elapsed:.2f} cores busy on average"
    )
    print("time per file in each stage (the check threads run side by side):")
    for label, seconds in clock.seconds.items():
        print(f"  {seconds / args.files * 1000:6.2f} ms  {label}")

    def median_ms(work: Callable[[], object], repeats: int = 7) -> float:
        times = []
        for _ in range(repeats):
            begun = time.perf_counter()
            work()
            times.append((time.perf_counter() - begun) * 1000)
        return statistics.median(times)

    sample = _variant(base, 10**6)
    check = median_ms(lambda: inspect_image(sample))
    decode = median_ms(lambda: load_image(sample, reduce_to=(256, 256)))
    digest = median_ms(lambda: hashlib.sha256(sample).digest())
    print(
        f"one {len(sample) / MB:.1f} MB file: integrity check {check:.2f} ms, full decode at "
        f"1/8 scale {decode:.2f} ms (check {decode / check:.0f}x faster), SHA-256 {digest:.2f} ms "
        f"({len(sample) / MB / digest * 1000:.0f} MB/s)"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", type=int, default=200)
    parser.add_argument("--per-request", type=int, default=10)
    parser.add_argument("--keep", action="store_true", help="keep the temp DB and files")
    run(parser.parse_args())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
