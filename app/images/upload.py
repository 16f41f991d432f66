"""Streaming multipart upload of many images in one request.

The body is parsed chunk by chunk as it arrives (python-multipart's push parser), so a
request never sits in memory or in a spool file as a whole: the per-file and
per-request limits are enforced as bytes arrive, and a file is refused from its first
bytes when its header says it is not an image or has too many pixels. Each file gets
its own outcome.

A file is held in memory while it arrives (one larger than ``SPOOL_BYTES`` goes to a
storage writer instead; at most ``MAX_BYTES_IN_FLIGHT`` wait at once) and then goes
through two stages off the receiving thread, so the next file streams in meanwhile: a
pool of check threads hashes it, verifies its structure and only then stores it
(several at once: a disk absorbs parallel writes and fsyncs far faster than one after
another), and one record thread looks up duplicates and writes the database rows in
the order the files arrived, several per transaction, keeping the session on a single
thread; the new files' folder entries are synced together just before their rows
commit, so a row never names a file a power cut could take away. A corrupt file never
reaches the store.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import logging
import math
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from PIL import Image as PILImage
from PIL import UnidentifiedImageError
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.auth.models import User
from app.config import Settings
from app.imagebudget import (
    DECODE_BYTES_PER_PIXEL,
    BudgetBusy,
    ImageMemoryBudget,
    declared_pixels,
    lower_thread_priority,
)
from app.images.exif import exif_metadata, has_exif
from app.images.models import Image
from app.images.schemas import FileOutcome, MetadataProblem, MetadataReport, UploadResult
from app.projects.models import Project
from app.storage import ObjectTooLarge, ObjectWriter, Storage, StoredObject
from ml.errors import ImageError
from ml.integrity import ImageInfo, inspect_image

log = logging.getLogger(__name__)

# Enough for the header of any format we accept (JPEG SOF can sit behind big EXIF).
SNIFF_BYTES = 256 * 1024
MAX_METADATA_BYTES = 10 * 1024 * 1024
METADATA_FIELD = "metadata"
# One part header line at most (python-multipart's default, ~4 KiB, refused a long
# file name and with it the whole request); the stored name is cut to 255 characters.
MAX_PART_HEADER_BYTES = 64 * 1024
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
METADATA_COLUMNS = ("filename", "site", "latitude", "longitude", "depth", "taken_at")


class UploadAborted(Exception):
    """The request as a whole must be refused (status and one-line reason)."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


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


def sanitise_filename(raw: str) -> str:
    """The last path component, without control characters (NUL included) or leading dots."""
    name = raw.replace("\\", "/").rsplit("/", 1)[-1]
    name = "".join(ch for ch in name if ch.isprintable()).strip().lstrip(".").strip()
    if not name:
        return "unnamed"
    if len(name) > 255:
        stem, dot, suffix = name.rpartition(".")
        name = (stem[: 250 - len(suffix)] + dot + suffix) if dot and len(suffix) < 10 else name
        name = name[:255]
    return name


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
    name: str = ""
    filename: str | None = None
    kind: str = "ignored"  # file | metadata | ignored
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


class UploadProcessor:
    """Feeds request body chunks through the multipart parser and stores each file."""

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
        # Decoding a file to check it takes its pixels' worth of the process's image
        # memory (None: unaccounted, for tools that run alone).
        self.budget = budget
        self.storage = storage
        self.project_id = project.id
        self.user_id = user.id
        self.limits = limits
        self.outcomes: list[FileOutcome] = []
        self.metadata = bytearray()
        self.metadata_seen = False
        self.received = 0
        self.ended = False
        self._part = _Part()
        self._files_seen = 0
        # The checks may decode whole images: at a lower priority than serving requests.
        self._checkers = ThreadPoolExecutor(
            CHECK_THREADS, thread_name_prefix="upload-check", initializer=lower_thread_priority
        )
        self._recorder = ThreadPoolExecutor(1, thread_name_prefix="upload-record")
        self._pending: list[tuple[Future[None], int]] = []
        self._settled = 0
        self._bytes_in_flight = 0
        # Each received file's check (None: refused while receiving), in order, and
        # those whose rows wait to be written in one transaction.
        self._checks: list[Future[_Checked] | None] = []
        self._unrecorded: list[tuple[_Part, _Checked | None]] = []
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[str, bytes] = {}
        callbacks: dict[str, Callable[..., None]] = {
            "on_part_begin": self._on_part_begin,
            "on_header_field": self._on_header_field,
            "on_header_value": self._on_header_value,
            "on_header_end": self._on_header_end,
            "on_headers_finished": self._on_headers_finished,
            "on_part_data": self._on_part_data,
            "on_part_end": self._on_part_end,
            "on_end": self._on_end,
        }
        self.parser = MultipartParser(
            boundary,
            callbacks,  # type: ignore[arg-type]
            max_header_size=MAX_PART_HEADER_BYTES,
        )

    # --- driving -------------------------------------------------------------
    # The request handler pushes body pieces with ``feed`` on the event loop (parsing
    # there saves a thread hop per piece; the files' checks and rows run on threads),
    # waits for ``next_to_wait`` while too much is in flight, then calls ``end``,
    # ``close`` and ``result`` (the last two block: off the event loop). ``run`` does
    # the same on one thread.

    def run(self, chunks: Iterable[bytes]) -> UploadResult:
        try:
            for chunk in chunks:
                self.feed(chunk)
                while (oldest := self.next_to_wait()) is not None:
                    oldest.result()
            self.end()
        finally:
            self.close()
        return self.result()

    def feed(self, chunk: bytes) -> None:
        """Parse the next piece of the body; raises UploadAborted when the request as
        a whole must be refused."""
        self.received += len(chunk)
        if self.received > self.limits.max_request_bytes:
            raise UploadAborted(
                413,
                f"request body exceeds the limit of {self.limits.max_request_bytes:,} "
                "bytes; upload fewer files per request",
            )
        try:
            self.parser.write(chunk)
        except MultipartParseError as exc:
            raise UploadAborted(400, f"malformed multipart body: {exc}") from exc

    def next_to_wait(self) -> Future[None] | None:
        """The oldest received file's record, while too many files or bytes are in
        flight to take more of the body (wait for it, then ask again), else None."""
        while self._settled < len(self._pending):
            oldest, size = self._pending[self._settled]
            if not oldest.done():
                over = (
                    len(self._pending) - self._settled > MAX_FILES_IN_FLIGHT
                    or self._bytes_in_flight > MAX_BYTES_IN_FLIGHT
                )
                return oldest if over else None
            oldest.result()  # a failure while storing a file fails the request
            self._settled += 1
            self._bytes_in_flight -= size
        return None

    def end(self) -> None:
        """The body is complete: it must have ended with its closing boundary."""
        self.parser.finalize()
        if not self.ended:
            raise UploadAborted(400, "multipart body ended before its closing boundary")

    def close(self) -> None:
        """Wait for the received files' checks and rows (blocks). Files received in
        full are kept even when the request fails later."""
        if self._part.writer is not None:
            self._part.writer.abort()
        self._checkers.shutdown(wait=True)
        self._recorder.shutdown(wait=True)

    def result(self) -> UploadResult:
        """Each file's outcome and the metadata report, once closed (blocks: the
        metadata goes to the database)."""
        for future, _ in self._pending:
            future.result()  # a failure while storing a file fails the request
        report = self._apply_metadata() if self.metadata_seen else None
        return UploadResult(files=self.outcomes, metadata=report)

    def _finish_later(self, part: _Part, checked: Future[_Checked] | None) -> None:
        """Queue a received file's database record behind the files before it."""
        self._bytes_in_flight += part.size
        self._checks.append(checked)
        recorded = self._recorder.submit(self._record, len(self._checks) - 1, part, checked)
        self._pending.append((recorded, part.size))

    # --- parser callbacks ----------------------------------------------------

    def _on_part_begin(self) -> None:
        self._part = _Part()
        self._headers = {}

    def _on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def _on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _on_header_end(self) -> None:
        self._headers[self._header_field.decode("latin-1").lower()] = bytes(self._header_value)
        self._header_field.clear()
        self._header_value.clear()

    def _on_headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get("content-disposition", b""))
        part = self._part
        part.name = options.get(b"name", b"").decode("utf-8", "replace")
        raw_filename = options.get(b"filename")
        if part.name == METADATA_FIELD:
            part.kind = "metadata"
            self.metadata_seen = True
        elif raw_filename is not None or "content-type" in self._headers:
            # A file part, even when the client left out an empty file name: it gets
            # an outcome ("unnamed") rather than being dropped without a word.
            part.kind = "file"
            part.filename = sanitise_filename((raw_filename or b"").decode("utf-8", "replace"))
            part.index = self._files_seen
            self._files_seen += 1

    def _on_part_data(self, data: bytes, start: int, end: int) -> None:
        part = self._part
        chunk = memoryview(data)[start:end]  # no copy: the parser is done with data
        if part.kind == "metadata":
            if len(self.metadata) + len(chunk) > MAX_METADATA_BYTES:
                raise UploadAborted(413, f"metadata CSV exceeds {MAX_METADATA_BYTES:,} bytes")
            self.metadata += chunk
            return
        if part.kind != "file":
            return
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

    def _on_part_end(self) -> None:
        part = self._part
        if part.kind != "file":
            return
        if part.rejected is None and not part.sniffed:
            self._sniff(part, complete=True)
        if part.rejected is not None:
            self._finish_later(part, None)
            return
        writer, part.writer = part.writer, None
        if writer is not None:
            self._finish_later(part, self._checkers.submit(self._check_and_commit, writer))
            return
        chunks, part.chunks = part.chunks, []
        self._finish_later(part, self._checkers.submit(self._check_and_put, chunks))

    def _on_end(self) -> None:
        self.ended = True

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

    def _inspect(self, data: bytes | memoryview) -> ImageInfo:
        """Size, type and integrity, so truncated and corrupt files are refused here
        rather than when first displayed: a structural check where the format allows
        (baseline JPEG, PNG: ~1 ms), a full decode otherwise (see ml.integrity)."""
        if self.budget is None:
            return inspect_image(data, max_pixels=self.limits.max_pixels)
        pixels = declared_pixels(data, fallback=self.limits.max_pixels)
        with self.budget.hold(min(pixels, self.limits.max_pixels) * DECODE_BYTES_PER_PIXEL):
            return inspect_image(data, max_pixels=self.limits.max_pixels)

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

    def _record(self, index: int, part: _Part, checked_later: Future[_Checked] | None) -> None:
        """Queue the file's outcome and row; write the queue in one transaction
        unless the next file has arrived already (then its task takes this one's
        along). Runs on the record thread, in the order the files arrived, so the
        last file's task always writes."""
        try:
            checked = checked_later.result() if checked_later is not None else None
        except BaseException:
            self._flush()  # the files before this one are kept
            raise
        self._unrecorded.append((part, checked))
        next_arrived = index + 1 < len(self._checks)
        if not next_arrived or len(self._unrecorded) >= RECORD_BATCH:
            self._flush()

    def _flush(self) -> None:
        batch, self._unrecorded = self._unrecorded, []
        if batch:
            self._record_batch(batch)

    def _record_batch(self, batch: list[tuple[_Part, _Checked | None]]) -> None:
        """Outcomes for consecutive files, with one duplicate lookup, one storage sync
        and one commit for all their new rows (a commit per file cost ~1 ms of the GIL
        each; a folder sync per file, one more disk flush each)."""
        keys = {c.stored.key for _, c in batch if c is not None and c.stored is not None}
        existing = self._existing_many(keys)
        first_with: dict[str, tuple[_Part, Image]] = {}
        for part, checked in batch:
            if checked is None or checked.stored is None or checked.info is None:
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
            if checked is None or checked.stored is None:
                reason = part.rejected if checked is None else checked.rejected
                self._outcome(part, "rejected", reason=reason)
                continue
            key = checked.stored.key
            if key in existing:
                image_id, filename = existing[key]
                self._duplicate(part, key, image_id, filename)
                continue
            first, image = first_with[key]
            if first is part:
                self._outcome(part, "stored", image_id=image.id, sha256=key)
            else:
                self._duplicate(part, key, image.id, image.original_filename)

    def _record_after_a_race(
        self, batch: list[tuple[_Part, _Checked | None]], conflict: IntegrityError
    ) -> None:
        """A file of ``batch`` arrived in a concurrent request a moment earlier: redo
        the files one transaction each; the one that lost the race is a duplicate."""
        if len(batch) > 1:
            for item in batch:
                self._record_batch([item])
            return
        part, checked = batch[0]
        assert checked is not None and checked.stored is not None
        key = checked.stored.key
        found = self._existing_many({key}).get(key)
        if found is None:
            raise conflict  # not the race: some other constraint
        self._duplicate(part, key, *found)

    def _new_image(self, part: _Part, stored: StoredObject, info: ImageInfo) -> Image:
        return Image(
            project_id=self.project_id,
            sha256=stored.key,
            original_filename=part.filename or "unnamed",
            width=info.width,
            height=info.height,
            size_bytes=stored.size,
            mime=info.mime,
            uploaded_by=self.user_id,
            **part.exif,
        )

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

    # --- metadata CSV ----------------------------------------------------------

    def _apply_metadata(self) -> MetadataReport:
        problems: list[MetadataProblem] = []
        try:
            text = bytes(self.metadata).decode("utf-8-sig")
        except UnicodeDecodeError:
            return MetadataReport(
                rows=0, matched=0, problems=[MetadataProblem(line=0, problem="not UTF-8 text")]
            )
        reader = csv.DictReader(io.StringIO(text))
        if reader.fieldnames is None:
            return MetadataReport(rows=0, matched=0, problems=[])
        columns = {name: (name or "").strip().lower() for name in reader.fieldnames}
        if "filename" not in columns.values():
            return MetadataReport(
                rows=0,
                matched=0,
                problems=[MetadataProblem(line=1, problem="no 'filename' column")],
            )
        unknown = sorted(set(columns.values()) - set(METADATA_COLUMNS) - {""})
        if unknown:
            problems.append(
                MetadataProblem(line=1, problem=f"ignored unknown columns: {', '.join(unknown)}")
            )
        by_name = {
            o.filename: o.image_id
            for o in self.outcomes
            if o.image_id is not None and o.status in ("stored", "duplicate")
        }
        rows = 0
        matched: list[int] = []
        seen: set[str] = set()
        for raw in reader:
            rows += 1
            line = reader.line_num
            row = {columns[k]: (v or "").strip() for k, v in raw.items() if k in columns}
            filename = sanitise_filename(row.get("filename", ""))
            if filename in seen:
                problems.append(
                    MetadataProblem(
                        line=line, filename=filename, problem="filename listed more than once"
                    )
                )
                continue
            seen.add(filename)
            image = self._match(filename, by_name)
            if image is None:
                problems.append(
                    MetadataProblem(
                        line=line, filename=filename, problem="no image with this filename"
                    )
                )
                continue
            try:
                values = parse_metadata_row(row)
            except ValueError as exc:
                problems.append(MetadataProblem(line=line, filename=filename, problem=str(exc)))
                continue
            for key, value in values.items():
                setattr(image, key, value)
            matched.append(line)
        self.session.commit()
        return MetadataReport(
            rows=rows, matched=len(matched), matched_lines=matched, problems=problems
        )

    def _match(self, filename: str, by_name: Mapping[str, int | None]) -> Image | None:
        image_id = by_name.get(filename)
        if image_id is not None:
            return self.session.get(Image, image_id)
        # Not in this request: an image uploaded earlier, if exactly one has that name.
        found = self.session.scalars(
            select(Image)
            .where(Image.project_id == self.project_id, Image.original_filename == filename)
            .limit(2)
        ).all()
        return found[0] if len(found) == 1 else None


def _reason(exc: ImageError) -> str:
    return str(exc).removeprefix("uploaded image: ")


def _number(value: str, name: str, low: float, high: float) -> float:
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"{name} is not a number: {value[:40]!r}") from None
    if not math.isfinite(number) or not low <= number <= high:
        raise ValueError(f"{name} {number} is outside {low}..{high}")
    return number


def parse_metadata_row(row: dict[str, str]) -> dict[str, Any]:
    """The metadata values present in one CSV row; raises ValueError with the reason."""
    values: dict[str, Any] = {}
    if any("\x00" in value for value in row.values()):
        raise ValueError("contains a NUL byte")
    if row.get("site"):
        if len(row["site"]) > 200:
            raise ValueError("site is longer than 200 characters")
        values["site"] = row["site"]
    if row.get("latitude"):
        values["latitude"] = _number(row["latitude"], "latitude", -90, 90)
    if row.get("longitude"):
        values["longitude"] = _number(row["longitude"], "longitude", -180, 180)
    if row.get("depth"):
        values["depth"] = _number(row["depth"], "depth", -12000, 12000)
    if row.get("taken_at"):
        try:
            taken = dt.datetime.fromisoformat(row["taken_at"].replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(
                f"taken_at is not an ISO 8601 date/time: {row['taken_at'][:40]!r}"
            ) from None
        values["taken_at"] = taken if taken.tzinfo else taken.replace(tzinfo=dt.UTC)
    return values
