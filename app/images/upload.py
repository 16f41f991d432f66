"""Streaming multipart upload of many images in one request.

The body is parsed chunk by chunk as it arrives (``app.multipart``), so a request
never sits in memory or in a spool file as a whole: the per-file and per-request
limits are enforced as bytes arrive, and a file is refused from its first bytes when
its header says it is not an image or has too many pixels. Each file gets its own
outcome.

A file is held in memory while it arrives (one larger than ``SPOOL_BYTES`` goes to a
storage writer instead) and is then checked and stored on a small pool of check
threads, so the next file streams in meanwhile: it is hashed, its structure verified
(decoded in full only where the structure cannot settle it, and only then does it
take image memory from the process's budget) and only then stored. Rows are written
by whoever drives the processor, in the order the files arrived, several per
transaction; the new files' folder entries are synced together just before their
rows commit, so a row never names a file a power cut could take away. A corrupt file
never reaches the store.
"""

from __future__ import annotations

import io
import logging
from collections import deque
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any

from PIL import Image as PILImage
from PIL import UnidentifiedImageError
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.auth.models import User
from app.config import Settings
from app.imagebudget import (
    DECODE_BYTES_PER_PIXEL,
    BudgetBusy,
    ImageMemoryBudget,
    lower_thread_priority,
)
from app.images.exif import exif_metadata, has_exif
from app.images.filenames import sanitise_filename, sanitise_folder
from app.images.mappable import mark_too_small
from app.images.metadata import MetadataSink, apply_metadata
from app.images.models import Image
from app.images.schemas import FileOutcome, UploadResult
from app.multipart import MultipartReader, PartHeaders, PartSink, too_large
from app.projects.models import Project
from app.storage import ObjectTooLarge, ObjectWriter, Storage, StoredObject
from ml.errors import ImageError
from ml.integrity import ImageInfo, inspect_image

log = logging.getLogger(__name__)

# Enough for the header of any format we accept (JPEG SOF can sit behind big EXIF).
SNIFF_BYTES = 256 * 1024
METADATA_FIELD = "metadata"
CHECK_THREADS = 4
# Files up to this size are kept in memory until checked; larger ones are streamed
# to a storage writer as they arrive and read back for the check.
SPOOL_BYTES = 32 * 1024 * 1024
# Files received but not yet recorded: bounds the memory they hold and open files.
MAX_FILES_IN_FLIGHT = 8
MAX_BYTES_IN_FLIGHT = 128 * 1024 * 1024  # four spooled files of the largest size
# Most rows written in one transaction.
RECORD_BATCH = 32
MAGIC: list[tuple[bytes, str]] = [
    (b"\xff\xd8\xff", "JPEG"),
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
    (b"BM", "BMP"),
]


@dataclass
class UploadLimits:
    max_file_bytes: int
    max_request_bytes: int
    max_pixels: int

    @classmethod
    def from_settings(cls, settings: Settings) -> UploadLimits:
        return cls(
            max_file_bytes=settings.max_upload_bytes,
            max_request_bytes=settings.max_request_bytes,
            max_pixels=settings.max_image_pixels,
        )


def _format_from_magic(head: bytes) -> str | None:
    for magic, name in MAGIC:
        if head.startswith(magic):
            return name
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WEBP"
    return None


def sniff(head: bytes, complete: bool, max_pixels: int) -> str | None:
    """A rejection reason from a file's first bytes, or None when it may be an image."""
    if not head:
        return "empty file"
    if _format_from_magic(head) is None:
        return "not an image (unrecognised format)"
    try:
        with PILImage.open(io.BytesIO(head)) as image:
            width, height = image.size
    except PILImage.DecompressionBombError:
        return f"too many pixels (limit {max_pixels:,})"
    except UnidentifiedImageError:
        # Its message is a repr of our buffer; a partial header may need more bytes.
        return "corrupt image (its header cannot be read)" if complete else None
    except (OSError, SyntaxError, ValueError) as exc:
        return f"corrupt image ({exc})" if complete else None
    if width * height > max_pixels:
        return f"too many pixels: {width}x{height} exceeds the limit of {max_pixels:,}"
    return None


@dataclass
class _Part:
    filename: str = "unnamed"
    folder: str | None = None
    index: int = 0
    head: bytearray = field(default_factory=bytearray)
    size: int = 0
    chunks: list[bytes | memoryview] = field(default_factory=list)
    writer: ObjectWriter | None = None  # once past SPOOL_BYTES
    rejected: str | None = None
    sniffed: bool = False
    # Position and capture time from the file's EXIF (app.images.exif).
    exif: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Checked:
    """What the check stage made of a received file: stored, or refused with a reason."""

    stored: StoredObject | None = None
    info: ImageInfo | None = None
    rejected: str | None = None


def _settled(checked: _Checked) -> Future[_Checked]:
    done: Future[_Checked] = Future()
    done.set_result(checked)
    return done


class _FileSink:
    """One file part's bytes, handed to the processor as they arrive."""

    def __init__(self, processor: UploadProcessor, part: _Part) -> None:
        self.processor = processor
        self.part = part

    def data(self, chunk: memoryview) -> None:
        self.processor._file_data(self.part, chunk)

    def end(self) -> None:
        self.processor._file_end(self.part)


class UploadProcessor:
    """Feeds request body chunks through the multipart reader and stores each file."""

    def __init__(
        self,
        *,
        session: Session,
        storage: Storage,
        project: Project,
        user: User,
        limits: UploadLimits,
        boundary: bytes,
        budget: ImageMemoryBudget | None = None,
    ) -> None:
        self.session = session
        # A file that must be decoded to be checked takes its pixels' worth of the
        # process's image memory (None: unaccounted, for tools that run alone).
        self.budget = budget
        self.storage = storage
        self.project_id = project.id
        self.grid = (project.grid_rows, project.grid_cols)
        self.user_id = user.id
        self.limits = limits
        self.outcomes: list[FileOutcome] = []
        self.metadata = bytearray()
        self.metadata_seen = False
        self._open_part: _Part | None = None
        self._files_seen = 0
        # The checks may decode whole images: at a lower priority than serving requests.
        self._checkers = ThreadPoolExecutor(
            CHECK_THREADS, thread_name_prefix="upload-check", initializer=lower_thread_priority
        )
        # Received files whose rows are not written yet, in arrival order, each with
        # its check, and the bytes they hold.
        self._unrecorded: deque[tuple[_Part, Future[_Checked]]] = deque()
        self._bytes_in_flight = 0
        self._failure: BaseException | None = None
        self.reader = MultipartReader(
            boundary,
            self._on_part,
            max_bytes=limits.max_request_bytes,
            too_large=too_large(limits.max_request_bytes) + "; upload fewer files per request",
        )

    # --- driving -------------------------------------------------------------
    # The request handler pushes body pieces with ``feed`` on the event loop (parsing
    # there saves a thread hop per piece; the files' checks run on threads). While
    # ``next_to_wait`` names a file it waits for that file's check and then calls
    # ``record_ready``; at the end it calls ``end``, ``close`` and ``result``. The
    # last three and ``record_ready`` block (off the event loop), one call at a time,
    # so the session is only ever used by one thread. ``run`` does all of it on one
    # thread.

    def run(self, chunks: Iterable[bytes]) -> UploadResult:
        try:
            for chunk in chunks:
                self.feed(chunk)
                while (oldest := self.next_to_wait()) is not None:
                    wait([oldest])
                    self.record_ready()
            self.end()
        finally:
            self.close()
        return self.result()

    @property
    def received(self) -> int:
        return self.reader.received

    def feed(self, chunk: bytes) -> None:
        """Parse the next piece of the body; raises BodyRefused when the request as
        a whole must be refused."""
        self.reader.feed(chunk)

    def next_to_wait(self) -> Future[_Checked] | None:
        """The oldest unrecorded file's check while too many files or bytes are in
        flight to take more of the body, else None."""
        over = (
            len(self._unrecorded) > MAX_FILES_IN_FLIGHT
            or self._bytes_in_flight > MAX_BYTES_IN_FLIGHT
        )
        return self._unrecorded[0][1] if over and self._unrecorded else None

    def record_ready(self) -> None:
        """Write the rows of the oldest files whose checks are done, in arrival order,
        up to RECORD_BATCH per transaction (blocks). A check that failed (a storage
        error) fails the request, but the files around it are still recorded."""
        batch: list[tuple[_Part, _Checked]] = []
        while self._unrecorded and self._unrecorded[0][1].done():
            part, check = self._unrecorded.popleft()
            self._bytes_in_flight -= part.size
            try:
                batch.append((part, check.result()))
            except Exception as exc:
                self._failure = self._failure or exc
                continue
            if len(batch) >= RECORD_BATCH:
                self._record_batch(batch)
                batch = []
        if batch:
            self._record_batch(batch)
        # End the transaction of the lookups too: a connection held until the next
        # batch would be held while the body streams, for as long as the client takes.
        self.session.commit()

    def file_refused(self) -> bool:
        """True while the file being received is already refused (its rest is drained
        unread), so that a caller making the body can leave that rest out."""
        return self._open_part is not None and self._open_part.rejected is not None

    def end(self) -> None:
        """The body is complete: it must have ended with its closing boundary."""
        self.reader.finish()

    def close(self) -> None:
        """Wait for the received files' checks and write their rows (blocks). Files
        received in full are kept even when the request fails later."""
        if self._open_part is not None and self._open_part.writer is not None:
            self._open_part.writer.abort()
        self._checkers.shutdown(wait=True)
        self.record_ready()

    def result(self) -> UploadResult:
        """Each file's outcome and the metadata report, once closed (blocks: the
        metadata goes to the database)."""
        if self._failure is not None:
            raise self._failure  # a failure while storing a file fails the request
        report = (
            apply_metadata(self.session, self.project_id, bytes(self.metadata), self.outcomes)
            if self.metadata_seen
            else None
        )
        return UploadResult(files=self.outcomes, metadata=report)

    def _finish_later(self, part: _Part, checked: Future[_Checked]) -> None:
        """Queue a received file's row behind the files before it."""
        self._bytes_in_flight += part.size
        self._unrecorded.append((part, checked))

    # --- what the reader hands over ---------------------------------------------

    def _on_part(self, headers: PartHeaders) -> PartSink | None:
        if headers.name == METADATA_FIELD:
            self.metadata_seen = True
            return MetadataSink(self.metadata)
        if not headers.is_file:
            return None
        # A file part, even when the client left out an empty file name: it gets an
        # outcome ("unnamed") rather than being dropped without a word.
        sent = headers.filename or ""
        part = _Part(
            filename=sanitise_filename(sent), folder=sanitise_folder(sent), index=self._files_seen
        )
        self._files_seen += 1
        self._open_part = part
        return _FileSink(self, part)

    def _file_data(self, part: _Part, chunk: memoryview) -> None:
        part.size += len(chunk)
        if part.rejected is not None:
            return  # drained without storing
        if part.size > self.limits.max_file_bytes:
            self._reject(part, f"too large: over the limit of {self.limits.max_file_bytes:,} bytes")
            return
        if not part.sniffed:
            part.head += chunk
            if len(part.head) >= SNIFF_BYTES:
                self._sniff(part, complete=False)
            return
        self._keep(part, chunk)

    def _keep(self, part: _Part, chunk: bytes | memoryview) -> None:
        if part.writer is None and part.size <= SPOOL_BYTES:
            part.chunks.append(chunk)
            return
        if part.writer is None:
            # Past SPOOL_BYTES (rare for survey photos) the pieces are written as they
            # arrive, on the receiving event loop: one page-cache write per piece.
            part.writer = self.storage.open_writer(max_bytes=self.limits.max_file_bytes)
            for kept in part.chunks:
                part.writer.write(kept)
            part.chunks = []
        try:
            part.writer.write(chunk)
        except ObjectTooLarge:
            self._reject(part, f"too large: over the limit of {self.limits.max_file_bytes:,} bytes")

    def _file_end(self, part: _Part) -> None:
        self._open_part = None
        if part.rejected is None and not part.sniffed:
            self._sniff(part, complete=True)
        if part.rejected is not None:
            self._finish_later(part, _settled(_Checked(rejected=part.rejected)))
            return
        writer, part.writer = part.writer, None
        if writer is not None:
            self._finish_later(part, self._checkers.submit(self._check_and_commit, writer))
            return
        chunks, part.chunks = part.chunks, []
        self._finish_later(part, self._checkers.submit(self._check_and_put, chunks))

    # --- per-file work -------------------------------------------------------

    def _reject(self, part: _Part, reason: str) -> None:
        part.rejected = reason
        part.head = bytearray()
        part.chunks = []
        if part.writer is not None:
            part.writer.abort()
            part.writer = None

    def _sniff(self, part: _Part, *, complete: bool) -> None:
        part.sniffed = True
        reason = sniff(bytes(part.head), complete, self.limits.max_pixels)
        if reason is not None:
            self._reject(part, reason)
            return
        if has_exif(part.head):
            part.exif = exif_metadata(part.head)
        part.chunks.append(bytes(part.head))
        part.head = bytearray()

    def _outcome(self, part: _Part, status: str, **kwargs: Any) -> None:
        self.outcomes.append(
            FileOutcome(
                index=part.index,
                filename=part.filename or "unnamed",
                status=status,  # type: ignore[arg-type]
                size_bytes=part.size,
                **kwargs,
            )
        )

    def _decode_guard(self, pixels: int) -> AbstractContextManager[None]:
        assert self.budget is not None
        return self.budget.hold(min(pixels, self.limits.max_pixels) * DECODE_BYTES_PER_PIXEL)

    def _inspect(self, data: bytes | memoryview) -> ImageInfo:
        """Size, type and integrity, so truncated and corrupt files are refused here
        rather than when first displayed: a structural check where the format allows
        (baseline JPEG, PNG), a full decode within the image memory budget otherwise
        (see ml.integrity)."""
        guard = self._decode_guard if self.budget is not None else None
        return inspect_image(data, max_pixels=self.limits.max_pixels, decode_guard=guard)

    def _check_and_put(self, chunks: list[bytes | memoryview]) -> _Checked:
        """Check a file held in memory, then store it. Runs on a check thread."""
        try:
            stored, info = self.storage.put_checked(
                chunks, self._inspect, max_bytes=self.limits.max_file_bytes, defer_sync=True
            )
        except ImageError as exc:
            return _Checked(rejected=_reason(exc))
        except BudgetBusy as exc:
            return _Checked(rejected=f"not stored: {exc.detail}")
        return _Checked(stored=stored, info=info)

    def _check_and_commit(self, writer: ObjectWriter) -> _Checked:
        """Check a file streamed to a writer, then commit it. Runs on a check thread."""
        try:
            info = self._inspect(writer.written())
        except ImageError as exc:
            writer.abort()
            return _Checked(rejected=_reason(exc))
        except BudgetBusy as exc:
            writer.abort()
            return _Checked(rejected=f"not stored: {exc.detail}")
        except BaseException:
            writer.abort()
            raise
        return _Checked(stored=writer.commit(), info=info)

    def _record_batch(self, batch: list[tuple[_Part, _Checked]]) -> None:
        """Outcomes for consecutive files, with one duplicate lookup, one storage sync
        and one commit for all their new rows (a commit per file holds the GIL once
        per file; a folder sync per file, one more disk flush each)."""
        keys = {c.stored.key for _, c in batch if c.stored is not None}
        existing = self._existing_many(keys)
        first_with: dict[str, tuple[_Part, Image]] = {}
        for part, checked in batch:
            if checked.stored is None or checked.info is None:
                continue
            key = checked.stored.key
            if key not in existing and key not in first_with:
                first_with[key] = (part, self._new_image(part, checked.stored, checked.info))
                self.session.add(first_with[key][1])
        if first_with:
            # The new files' names become durable together, before any row names them.
            self.storage.sync(first_with)
            try:
                self.session.commit()
            except IntegrityError as conflict:
                self.session.rollback()
                self._record_after_a_race(batch, conflict)
                return
        for part, checked in batch:
            if checked.stored is None:
                self._outcome(part, "rejected", reason=checked.rejected)
                continue
            key = checked.stored.key
            if key in existing:
                image_id, filename = existing[key]
                self._duplicate(part, key, image_id, filename)
                continue
            first, image = first_with[key]
            if first is part:
                self._outcome(
                    part,
                    "stored",
                    image_id=image.id,
                    sha256=key,
                    unmappable_reason=image.unmappable_reason,
                )
            else:
                self._duplicate(part, key, image.id, image.original_filename)

    def _record_after_a_race(
        self, batch: list[tuple[_Part, _Checked]], conflict: IntegrityError
    ) -> None:
        """A file of ``batch`` arrived in a concurrent request a moment earlier: redo
        the files one transaction each; the one that lost the race is a duplicate."""
        if len(batch) > 1:
            for item in batch:
                self._record_batch([item])
            return
        part, checked = batch[0]
        assert checked.stored is not None
        key = checked.stored.key
        found = self._existing_many({key}).get(key)
        if found is None:
            raise conflict  # not the race: some other constraint
        self._duplicate(part, key, *found)

    def _new_image(self, part: _Part, stored: StoredObject, info: ImageInfo) -> Image:
        image = Image(
            project_id=self.project_id,
            sha256=stored.key,
            original_filename=part.filename or "unnamed",
            folder=part.folder,
            width=info.width,
            height=info.height,
            size_bytes=stored.size,
            mime=info.mime,
            uploaded_by=self.user_id,
            **part.exif,
        )
        # Stored all the same (it can be tagged and seen), but no model can map it.
        mark_too_small(image, *self.grid)
        return image

    def _existing_many(self, keys: set[str]) -> dict[str, tuple[int, str]]:
        """Images of this project with these content hashes: id and file name."""
        if not keys:
            return {}
        rows = self.session.execute(
            select(Image.sha256, Image.id, Image.original_filename).where(
                Image.project_id == self.project_id, Image.sha256.in_(keys)
            )
        )
        return {sha256: (image_id, filename) for sha256, image_id, filename in rows}

    def _duplicate(self, part: _Part, key: str, image_id: int, filename: str) -> None:
        self._outcome(
            part,
            "duplicate",
            image_id=image_id,
            sha256=key,
            reason=f"same content as image {image_id} ({filename})",
        )


def _reason(exc: ImageError) -> str:
    return str(exc).removeprefix("uploaded image: ")
