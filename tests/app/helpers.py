"""Small builders for test inputs: images in memory and raw multipart bodies."""

from __future__ import annotations

import io
import struct
import zlib

from PIL import Image


def jpeg_bytes(
    width: int = 64, height: int = 48, colour: tuple[int, int, int] = (10, 120, 60)
) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (width, height), colour).save(out, format="JPEG", quality=90)
    return out.getvalue()


def png_bytes(
    width: int = 40, height: int = 30, colour: tuple[int, int, int] = (0, 0, 255)
) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (width, height), colour).save(out, format="PNG")
    return out.getvalue()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_header_claiming(width: int, height: int) -> bytes:
    """A tiny PNG whose IHDR declares ``width`` x ``height`` (a decompression bomb header)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 16)
    return (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")
    )


BOUNDARY = "seagrass-test-boundary-7d1f"


def multipart(parts: list[tuple[str, bytes | str, bytes]], boundary: str = BOUNDARY) -> bytes:
    """A multipart/form-data body from (field name, raw filename, content) triples.

    Filenames go in as raw bytes, so tests can send NUL bytes and ``../`` unescaped.
    """
    out = bytearray()
    for name, filename, content in parts:
        raw = filename.encode() if isinstance(filename, str) else filename
        out += f"--{boundary}\r\n".encode()
        out += (
            b'Content-Disposition: form-data; name="'
            + name.encode()
            + b'"; filename="'
            + raw
            + b'"\r\n'
        )
        out += b"Content-Type: application/octet-stream\r\n\r\n"
        out += content + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out)


def multipart_headers(headers: dict[str, str], boundary: str = BOUNDARY) -> dict[str, str]:
    return {**headers, "Content-Type": f"multipart/form-data; boundary={boundary}"}
