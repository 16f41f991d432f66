"""Position and capture time from a photo's EXIF block (camera GPS and clock), read
from the first bytes of the file at upload; a metadata CSV given with the upload wins."""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import math
from typing import Any

from PIL import Image as PILImage
from PIL import UnidentifiedImageError

GPS_IFD = 0x8825
EXIF_IFD = 0x8769
DATETIME = 0x0132
DATETIME_ORIGINAL = 0x9003
OFFSET_TIME_ORIGINAL = 0x9011


def _degrees(value: Any, ref: Any, limit: float) -> float | None:
    """Degrees from EXIF (degrees, minutes, seconds) rationals and an N/S/E/W ref."""
    try:
        d, m, s = (float(v) for v in value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    degrees = d + m / 60 + s / 3600
    if str(ref).strip().upper() in ("S", "W"):
        degrees = -degrees
    if not math.isfinite(degrees) or not -limit <= degrees <= limit:
        return None
    return round(degrees, 7)


def _taken_at(text: Any, offset: Any) -> dt.datetime | None:
    try:
        naive = dt.datetime.strptime(str(text).strip("\x00 "), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    zone: dt.tzinfo = dt.UTC  # no offset recorded: UTC, as a metadata CSV's naive times
    if isinstance(offset, str):
        with contextlib.suppress(ValueError):
            zone = dt.datetime.strptime(offset.strip("\x00 "), "%z").tzinfo or dt.UTC
    return naive.replace(tzinfo=zone)


def has_exif(head: bytes | bytearray | memoryview) -> bool:
    """Whether the first bytes hold an EXIF block (JPEG APP1 or PNG eXIf): a cheap test
    before opening the header with Pillow."""
    start = bytes(head[:65536])
    return b"Exif\x00\x00" in start or b"eXIf" in start


def exif_metadata(head: bytes | bytearray | memoryview) -> dict[str, Any]:
    """``latitude``, ``longitude`` and ``taken_at`` found in the EXIF of a file's first
    bytes; missing or unreadable values are left out (never an error)."""
    try:
        with PILImage.open(io.BytesIO(bytes(head))) as img:
            exif = img.getexif()
            gps = exif.get_ifd(GPS_IFD)
            sub = exif.get_ifd(EXIF_IFD)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, KeyError, TypeError):
        return {}
    out: dict[str, Any] = {}
    latitude = _degrees(gps.get(2), gps.get(1, "N"), 90) if 2 in gps else None
    longitude = _degrees(gps.get(4), gps.get(3, "E"), 180) if 4 in gps else None
    if latitude is not None and longitude is not None:
        out["latitude"], out["longitude"] = latitude, longitude
    taken = _taken_at(
        sub.get(DATETIME_ORIGINAL) or exif.get(DATETIME), sub.get(OFFSET_TIME_ORIGINAL)
    )
    if taken is not None:
        out["taken_at"] = taken
    return out
