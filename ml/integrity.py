"""Is a stored image file whole? A cheap structural check, with a full decode as fallback.

Decoding a 12 Mpx survey JPEG just to refuse broken uploads costs ~20 ms even at 1/8
scale (the entropy data must be Huffman-decoded), which is slower than writing the
file. What a decode actually refuses is structural: a file cut short, or a marker
where none may be (random bytes in the entropy data). Both are visible without
decoding:

- baseline JPEG: the header segments fit in the file, and inside the entropy-coded
  data every 0xFF byte is stuffing (``FF 00``), a restart marker (``FF D0-D7``) or
  fill, up to an end-of-image marker that ends the file;
- PNG: every chunk fits and its CRC-32 matches, ending with IEND, and the image data
  inflates to exactly the rows its header declares (counted, never kept: a header that
  claims many pixels over a few bytes of data is refused here, not at first display).

Anything these rules cannot settle (progressive JPEG, several scans, data after the
end marker, TIFF, BMP, WebP) is decoded in full, so the answer never gets weaker
than a decode's. Bit flips that keep the structure valid pass both ways: libjpeg only
warns about them.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from PIL import Image

from ml.errors import ImageError
from ml.imageio import DEFAULT_MAX_PIXELS, load_image, upright_size

Checked = Literal["structure", "decoded"]
# A whole file in memory: bytes, or a view of a buffer the caller reuses.
Bytes = bytes | memoryview

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Markers that may sit between the scans of a valid JPEG: the structural rules stop
# there and a full decode decides.
_BETWEEN_SCANS = frozenset({0xC4, 0xDA, 0xDB, 0xDC, 0xDD, 0xFE, *range(0xE0, 0xF0)})
_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
# PNG colour type -> samples per pixel; Adam7's passes as (x0, y0, dx, dy).
_PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
_ADAM7 = (
    (0, 0, 8, 8),
    (4, 0, 8, 8),
    (0, 4, 4, 8),
    (2, 0, 4, 4),
    (0, 2, 2, 4),
    (1, 0, 2, 2),
    (0, 1, 1, 2),
)
# Inflated PNG data is counted in pieces of this size, so it is never held whole.
_INFLATE_STEP = 1024 * 1024


@dataclass(frozen=True)
class ImageInfo:
    """Size after EXIF orientation, format and MIME type, and how it was verified."""

    width: int
    height: int
    format: str
    mime: str
    checked: Checked


class _Undecided(Exception):
    """The structural rules cannot settle this file; decode it."""


def _corrupt(name: str, reason: str) -> ImageError:
    return ImageError(f"{name}: corrupt or truncated image ({reason})")


def _check_jpeg(data: Bytes, name: str) -> None:
    size = len(data)
    pos = 2
    while True:  # header segments up to the (first) start of scan
        if pos + 4 > size:
            raise _corrupt(name, "truncated: the file ends inside its header")
        if data[pos] != 0xFF:
            raise _corrupt(name, f"no marker at byte {pos} of the header")
        while pos + 1 < size and data[pos + 1] == 0xFF:
            pos += 1  # fill bytes before a marker
        if pos + 4 > size:
            raise _corrupt(name, "truncated: the file ends inside its header")
        marker = data[pos + 1]
        if marker in _STANDALONE:
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        end = pos + 2 + length
        if length < 2 or end > size:
            raise _corrupt(name, f"truncated: segment 0xFF{marker:02X} runs past the end")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if length < 8:
                raise _corrupt(name, f"frame header 0xFF{marker:02X} is too short")
            if marker > 0xC1 or data[pos + 4] != 8:
                raise _Undecided  # progressive, lossless, arithmetic-coded or 12-bit
        if marker == 0xDA:
            pos = end
            break
        if marker == 0xD9:
            raise _corrupt(name, "end-of-image marker before any image data")
        pos = end
    scan = np.frombuffer(data, dtype=np.uint8, offset=pos)
    after_ff = np.flatnonzero(scan[:-1] == 0xFF) + 1
    following = scan[after_ff]
    allowed = (
        (following == 0x00) | (following == 0xFF) | ((following >= 0xD0) & (following <= 0xD7))
    )
    markers = after_ff[~allowed]
    if markers.size == 0:
        raise _corrupt(name, "truncated: the image data ends before its end-of-image marker")
    first = int(markers[0])
    marker = int(scan[first])
    if marker == 0xD9:
        if pos + first + 1 != size:
            raise _Undecided  # data after the end marker (a second image, a trailer)
        return
    if marker in _BETWEEN_SCANS:
        raise _Undecided
    raise _corrupt(name, f"unexpected marker 0xFF{marker:02X} inside the image data")


def _png_data_size(ihdr: Bytes) -> int | None:
    """Bytes the image data of a PNG with this IHDR inflates to (filter bytes included),
    or None for a header the decoder must judge."""
    if len(ihdr) != 13:
        return None
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
    samples = _PNG_SAMPLES.get(colour)
    if samples is None or interlace > 1 or depth not in (1, 2, 4, 8, 16):
        return None
    bits = samples * depth
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    total = 0
    for x0, y0, dx, dy in passes:
        columns = max(0, -(-(width - x0) // dx))
        rows = max(0, -(-(height - y0) // dy))
        if columns and rows:
            total += rows * (1 + (columns * bits + 7) // 8)
    return total


class _PngData:
    """Inflates a PNG's IDAT chunks as they come, counting the bytes, keeping none."""

    def __init__(self, expected: int | None, name: str) -> None:
        self.expected = expected
        self.name = name
        self.produced = 0
        self._inflater = zlib.decompressobj()

    def feed(self, data: Bytes) -> None:
        if self.expected is None:
            return
        pending: Bytes = data
        try:
            while pending:
                self._count(self._inflater.decompress(pending, _INFLATE_STEP))
                pending = self._inflater.unconsumed_tail
        except zlib.error as exc:
            raise _corrupt(self.name, f"its image data does not inflate: {exc}") from exc

    def finish(self) -> None:
        if self.expected is None:
            return
        try:
            self._count(self._inflater.flush())
        except zlib.error as exc:
            raise _corrupt(self.name, f"its image data does not inflate: {exc}") from exc
        if self.produced < self.expected:
            raise _corrupt(
                self.name,
                f"truncated: its image data holds {self.produced:,} of the "
                f"{self.expected:,} bytes its header declares",
            )
        if not self._inflater.eof:
            raise _Undecided  # all rows there, the stream unfinished: the decoder decides

    def _count(self, out: bytes) -> None:
        self.produced += len(out)
        if self.produced > self.expected:  # type: ignore[operator]
            raise _Undecided  # more data than rows: decoders ignore or refuse the rest


def _check_png(data: Bytes, name: str) -> None:
    pos, size = len(_PNG_SIGNATURE), len(data)
    image_data: _PngData | None = None
    while True:
        if pos + 12 > size:
            raise _corrupt(name, "truncated: the file ends inside a chunk")
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > size:
            raise _corrupt(name, f"truncated: chunk {kind!r} runs past the end")
        (crc,) = struct.unpack_from(">I", data, end - 4)
        if zlib.crc32(data[pos + 4 : end - 4]) != crc:
            raise _corrupt(name, f"chunk {kind.decode('latin-1')!r} fails its CRC check")
        if image_data is None:
            if kind != b"IHDR":
                raise _corrupt(name, "its first chunk is not IHDR")
            image_data = _PngData(_png_data_size(data[pos + 8 : end - 4]), name)
        elif kind == b"IDAT":
            image_data.feed(data[pos + 8 : end - 4])
        if kind == b"IEND":
            if end != size:
                raise _Undecided
            image_data.finish()
            return
        pos = end


def check_structure(data: Bytes, image_format: str, name: str = "uploaded image") -> bool:
    """True when ``data`` (a whole file) is structurally complete, False when only a
    decode can tell; raises ImageError with the reason when it is broken."""
    try:
        if image_format == "JPEG" and data[:2] == b"\xff\xd8":
            _check_jpeg(data, name)
            return True
        if image_format == "PNG" and data[: len(_PNG_SIGNATURE)] == _PNG_SIGNATURE:
            _check_png(data, name)
            return True
    except _Undecided:
        pass
    return False


def _header(data: Bytes, name: str, max_pixels: int) -> tuple[int, int, str]:
    try:
        with Image.open(_reader(data)) as image:
            image_format = image.format or ""
            try:
                width, height = upright_size(image)
            except Exception:  # unreadable EXIF: the structure check or decode decides
                width, height = image.size
    except Image.DecompressionBombError as exc:
        raise ImageError(f"{name}: too many pixels (decompression bomb): {exc}") from exc
    except Exception:  # Pillow raises many types; the decode gives the one-line reason
        return 0, 0, ""
    if width * height > max_pixels:
        raise ImageError(
            f"{name}: {width}x{height} px exceeds the limit of {max_pixels:,} pixels "
            "(possible decompression bomb)"
        )
    return width, height, image_format


class _ViewReader(io.RawIOBase):
    """A read-only file over a memoryview, without copying it (BytesIO would)."""

    def __init__(self, view: memoryview) -> None:
        self._view = view
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        chunk = self._view[self._pos : self._pos + len(buffer)]
        buffer[: len(chunk)] = chunk
        self._pos += len(chunk)
        return len(chunk)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: len(self._view)}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def tell(self) -> int:
        return self._pos


def _reader(data: Bytes) -> BinaryIO:
    if isinstance(data, bytes):
        return io.BytesIO(data)  # shares the bytes object
    return io.BufferedReader(_ViewReader(data))


def inspect_image(
    source: str | Path | Bytes,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    decode_guard: Callable[[int], AbstractContextManager[object]] | None = None,
) -> ImageInfo:
    """Size, format and integrity of an image file, as cheaply as the format allows.

    Only a file the structural rules cannot settle is decoded; that decode runs inside
    ``decode_guard(pixels)`` when given (the pixels its header declares, ``max_pixels``
    when it declares none), so a caller can account for the memory only decodes take.
    Raises ImageError (one line) for anything that is not a whole, usable image.
    """
    name = str(source) if isinstance(source, str | Path) else "uploaded image"
    if isinstance(source, bytes | memoryview):
        data = source
    else:
        try:
            data = Path(source).read_bytes()
        except FileNotFoundError as exc:
            raise ImageError(f"{name}: file not found") from exc
        except IsADirectoryError as exc:
            raise ImageError(f"{name}: is a directory, not an image") from exc
    width, height, image_format = _header(data, name, max_pixels)
    checked: Checked = "structure"
    if not image_format or not check_structure(data, image_format, name):
        guard = decode_guard(width * height or max_pixels) if decode_guard else nullcontext()
        with guard:
            # A path is passed on so that the decode's error names the file.
            loaded = load_image(
                bytes(data) if isinstance(source, memoryview) else source,
                max_pixels=max_pixels,
                reduce_to=(256, 256),
            )
        width, height, checked = loaded.width, loaded.height, "decoded"
        if not image_format:
            with Image.open(_reader(data)) as image:
                image_format = image.format or ""
    mime = Image.MIME.get(image_format, "application/octet-stream")
    return ImageInfo(width=width, height=height, format=image_format, mime=mime, checked=checked)
