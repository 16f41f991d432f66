"""Reading a ``POST /predict`` body: the image (multipart field ``file`` or a raw image
body) and its form fields, every size bounded while the bytes arrive."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field

from app import multipart
from app.deps import MAX_DB_ID
from app.errors import ProblemError
from app.images.upload import SNIFF_BYTES, sanitise_filename, sniff

# Raw image bodies accepted besides multipart (a robot posting a frame as is).
IMAGE_MEDIA_TYPES = frozenset(
    {"image/jpeg", "image/png", "image/tiff", "image/webp", "image/bmp", "image/x-ms-bmp"}
)
FORM_FIELDS = ("project_id", "model_version_id", "rows", "cols", "overlay")
MAX_FIELD_BYTES = 1024
MAX_GRID_SIDE = 10_000


@dataclass
class PredictBody:
    data: bytes | None = None
    filename: str = "image"
    fields: dict[str, str] = field(default_factory=dict)
    files: int = 0


class _Collect:
    """One part's bytes in memory, at most ``limit`` of them (None: the body's limit)."""

    def __init__(self, name: str, limit: int | None, on_end: Callable[[_Collect], None]) -> None:
        self.name = name
        self.limit = limit
        self.buffer = bytearray()
        self._on_end = on_end

    def data(self, chunk: memoryview) -> None:
        self.buffer += chunk
        if self.limit is not None and len(self.buffer) > self.limit:
            raise ProblemError(422, f"form field {self.name!r} is longer than 1 KiB")

    def end(self) -> None:
        self._on_end(self)


async def read_predict_body(
    chunks: AsyncIterator[bytes], content_type: str, content_length: str | None, max_bytes: int
) -> PredictBody:
    """The image (multipart field ``file``, or a raw image body) and the form fields,
    with the size limit enforced as bytes arrive."""
    media, options = multipart.media_type(content_type)
    multipart.check_declared_length(content_length, max_bytes)
    if media in IMAGE_MEDIA_TYPES:
        return PredictBody(data=await read_limited(chunks, max_bytes), files=1)
    if media != multipart.MULTIPART:
        raise ProblemError(
            415,
            "send the image as multipart/form-data (field 'file') or as a raw image body "
            f"(Content-Type image/jpeg, image/png, ...); got {media or 'no content type'!r}",
        )
    body = PredictBody()

    def file_done(part: _Collect) -> None:
        body.files += 1
        if body.files > 1:
            raise ProblemError(
                400, "send one image per request; use POST /api/v1/predict/jobs for many"
            )
        body.data = bytes(part.buffer)

    def field_done(part: _Collect) -> None:
        body.fields[part.name] = part.buffer.decode("utf-8", "replace").strip()

    def on_part(headers: multipart.PartHeaders) -> _Collect | None:
        if headers.name == "file":
            body.filename = _display_name(headers.filename)
            return _Collect("file", None, file_done)
        # Other fields are read (within their limit) and only the known ones kept.
        known = headers.name in FORM_FIELDS
        return _Collect(headers.name, MAX_FIELD_BYTES, field_done if known else _ignore)

    reader = multipart.MultipartReader(multipart.boundary_of(options), on_part, max_bytes=max_bytes)
    await reader.read(chunks)
    return body


def _ignore(part: _Collect) -> None:
    return None


async def read_limited(chunks: AsyncIterator[bytes], max_bytes: int) -> bytes:
    out = bytearray()
    async for chunk in chunks:
        out += chunk
        if len(out) > max_bytes:
            raise ProblemError(413, multipart.too_large(max_bytes))
    return bytes(out)


def _display_name(raw: str | None) -> str:
    return sanitise_filename(raw) if raw else "image"


def check_image_bytes(data: bytes | None, max_pixels: int) -> bytes:
    """Refuse what is not an image from its header, with the matching status."""
    if data is None:
        raise ProblemError(400, "no image: send it in the multipart field 'file'")
    reason = sniff(data[:SNIFF_BYTES], complete=len(data) <= SNIFF_BYTES, max_pixels=max_pixels)
    if reason is None:
        return data
    if reason.startswith("empty"):
        raise ProblemError(400, "the image is empty (0 bytes)")
    if reason.startswith("not an image"):
        raise ProblemError(415, "the file is not an image (JPEG, PNG, TIFF, WebP or BMP)")
    if reason.startswith("too many pixels"):
        raise ProblemError(413, f"image has {reason}")
    raise ProblemError(422, reason)


def parse_int(name: str, value: str | int | None, low: int, high: int) -> int | None:
    if value is None or value == "":
        return None
    try:
        number = int(value)
    except (TypeError, ValueError):
        raise ProblemError(422, f"{name}: expected an integer, got {str(value)[:40]!r}") from None
    if not low <= number <= high:
        raise ProblemError(422, f"{name}: must be between {low} and {high}, got {number}")
    return number


def parse_bool(name: str, value: str | bool | None) -> bool:
    if value is None or value == "" or isinstance(value, bool):
        return bool(value)
    text = value.strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ProblemError(422, f"{name}: expected true or false, got {value[:40]!r}")


@dataclass(frozen=True)
class PredictParams:
    """What a prediction asks for; form fields override the query parameters."""

    project_id: int | None = None
    model_version_id: int | None = None
    rows: int | None = None
    cols: int | None = None
    overlay: bool = False

    def with_fields(self, fields: dict[str, str]) -> PredictParams:
        overlay = fields.get("overlay")
        return PredictParams(
            project_id=parse_int("project_id", fields.get("project_id"), 1, MAX_DB_ID)
            or self.project_id,
            model_version_id=parse_int(
                "model_version_id", fields.get("model_version_id"), 1, MAX_DB_ID
            )
            or self.model_version_id,
            rows=parse_int("rows", fields.get("rows"), 1, MAX_GRID_SIDE) or self.rows,
            cols=parse_int("cols", fields.get("cols"), 1, MAX_GRID_SIDE) or self.cols,
            overlay=self.overlay if overlay is None else parse_bool("overlay", overlay),
        )
