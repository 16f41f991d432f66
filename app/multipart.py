"""The one multipart/form-data reader that the upload, import and predict endpoints share.

The body is parsed piece by piece as it arrives (python-multipart's push parser), so a
request never sits in memory or in a spool file as a whole: the request's byte limit
is enforced as bytes arrive, and each part's bytes go straight to what the caller made
for that part. Everything the client got wrong is a ``BodyRefused`` with the status
to answer and a one-line reason.
"""

from __future__ import annotations

from collections.abc import AsyncIterable, Callable
from dataclasses import dataclass
from typing import Protocol

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from app.errors import ProblemError

MULTIPART = "multipart/form-data"
MAX_BOUNDARY = 200
# One part header line at most (python-multipart's default, ~4 KiB, refused a long
# file name and with it the whole request; names are cut to size by each endpoint).
MAX_PART_HEADER_BYTES = 64 * 1024


class BodyRefused(ProblemError):
    """The request body as a whole must be refused (status and one-line reason); it
    answers as a problem wherever it is not caught."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(status, detail)


@dataclass(frozen=True)
class PartHeaders:
    """What a part says about itself: its field name, the file name as sent (None when
    absent) and whether it declared a content type (a file part, even unnamed)."""

    name: str
    filename: str | None
    has_content_type: bool

    @property
    def is_file(self) -> bool:
        return self.filename is not None or self.has_content_type


class PartSink(Protocol):
    """Receives one part's bytes (``data`` may be called many times), then ``end``."""

    def data(self, chunk: memoryview) -> None: ...

    def end(self) -> None: ...


def media_type(content_type: str | None) -> tuple[str, dict[bytes, bytes]]:
    """The lower-cased media type of a Content-Type header and its parameters."""
    media, options = parse_options_header(content_type or "")
    return media.decode("latin-1").lower(), options


def boundary_of(options: dict[bytes, bytes]) -> bytes:
    """The boundary parameter of a multipart Content-Type; BodyRefused (400) without one."""
    boundary = options.get(b"boundary")
    if not boundary or len(boundary) > MAX_BOUNDARY:
        raise BodyRefused(400, "multipart/form-data without a valid boundary parameter")
    return boundary


def upload_boundary(
    options: dict[bytes, bytes], content_length: str | None, max_bytes: int
) -> bytes:
    """The boundary of a multipart upload whose declared length is within the limit."""
    boundary = boundary_of(options)
    check_declared_length(content_length, max_bytes)
    return boundary


def check_declared_length(content_length: str | None, max_bytes: int) -> None:
    """Refuse a body whose Content-Length is over the limit before reading any of it."""
    declared = content_length or ""
    if declared.isascii() and declared.isdigit() and int(declared) > max_bytes:
        raise BodyRefused(413, too_large(max_bytes))


def too_large(max_bytes: int) -> str:
    return f"request body exceeds the limit of {max_bytes:,} bytes"


class MultipartReader:
    """Feeds body pieces through the parser; ``on_part`` is called with each part's
    headers and returns the sink for its bytes, or None to drain the part unread.

    ``too_large`` words the 413 for a body past ``max_bytes`` (endpoints say what to do
    about it differently). Exceptions raised by ``on_part`` or a sink (a BodyRefused
    for a field that is too long, say) propagate from ``feed``.
    """

    def __init__(
        self,
        boundary: bytes,
        on_part: Callable[[PartHeaders], PartSink | None],
        *,
        max_bytes: int,
        too_large: str | None = None,
    ) -> None:
        self.max_bytes = max_bytes
        self.received = 0
        self.ended = False
        self._too_large = too_large
        self._on_part = on_part
        self._sink: PartSink | None = None
        self._field = bytearray()
        self._value = bytearray()
        self._headers: dict[str, bytes] = {}
        callbacks: dict[str, Callable[..., None]] = {
            "on_part_begin": self._begin,
            "on_header_field": self._header_field,
            "on_header_value": self._header_value,
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._data,
            "on_part_end": self._part_end,
            "on_end": self._end,
        }
        self._parser = MultipartParser(
            boundary,
            callbacks,  # type: ignore[arg-type]
            max_header_size=MAX_PART_HEADER_BYTES,
        )

    def feed(self, chunk: bytes) -> None:
        """Parse the next piece of the body; raises BodyRefused."""
        self.received += len(chunk)
        if self.received > self.max_bytes:
            raise BodyRefused(413, self._too_large or too_large(self.max_bytes))
        try:
            self._parser.write(chunk)
        except MultipartParseError as exc:
            raise BodyRefused(400, f"malformed multipart body: {exc}") from exc

    def finish(self) -> None:
        """The body is complete: it must have ended with its closing boundary."""
        try:
            self._parser.finalize()  # newer python-multipart raises on a body it never parsed
        except MultipartParseError as exc:
            raise BodyRefused(400, f"malformed multipart body: {exc}") from exc
        if not self.ended:
            raise BodyRefused(400, "multipart body ended before its closing boundary")

    async def read(self, chunks: AsyncIterable[bytes]) -> None:
        """Feed a whole body and finish it."""
        async for chunk in chunks:
            if chunk:
                self.feed(chunk)
        self.finish()

    # --- parser callbacks ----------------------------------------------------

    def _begin(self) -> None:
        self._headers = {}
        self._sink = None

    def _header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def _header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def _header_end(self) -> None:
        self._headers[self._field.decode("latin-1").lower()] = bytes(self._value)
        self._field.clear()
        self._value.clear()

    def _headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get("content-disposition", b""))
        raw_filename = options.get(b"filename")
        self._sink = self._on_part(
            PartHeaders(
                name=options.get(b"name", b"").decode("utf-8", "replace"),
                filename=None if raw_filename is None else raw_filename.decode("utf-8", "replace"),
                has_content_type="content-type" in self._headers,
            )
        )

    def _data(self, data: bytes, start: int, end: int) -> None:
        if self._sink is not None:
            self._sink.data(memoryview(data)[start:end])  # no copy: the parser is done with data

    def _part_end(self) -> None:
        sink, self._sink = self._sink, None
        if sink is not None:
            sink.end()

    def _end(self) -> None:
        self.ended = True
