"""Decode survey photos into RGB, whatever their mode and EXIF orientation."""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from PIL import Image, UnidentifiedImageError

from ml.errors import ImageError

# Pillow's own bomb limit is about 89 Mpx; a 4624x2600 survey photo is 12 Mpx, and
# large orthomosaic tiles reach ~100 Mpx. Callers can lower or raise it.
DEFAULT_MAX_PIXELS = 150_000_000
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"})

ImageSource = str | Path | bytes | BinaryIO
# EXIF orientation -> the transpose that shows the photo upright.
_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}
# Orientations shown a quarter turn from how they are stored: width and height swap.
_QUARTER_TURNS = frozenset({5, 6, 7, 8})


@dataclass
class LoadedImage:
    """An RGB image and the size of the photo it came from (after EXIF rotation).

    ``image`` may be smaller than ``width`` x ``height`` when it was decoded at reduced
    scale (JPEG draft mode); grid boxes always refer to the full-size photo.
    """

    image: Image.Image
    width: int
    height: int


def header_orientation(image: Image.Image) -> int:
    """The EXIF orientation (1-8) of an opened image, from what Pillow read with its
    header, never decoding the pixels. A PNG's orientation counts only when its eXIf
    chunk comes before the pixel data (where writers put it): Pillow would decode the
    whole image to look for one after it, hundreds of megabytes for a large PNG."""
    if image.format == "PNG" and "exif" not in image.info:
        return 1
    orientation = image.getexif().get(0x0112, 1)
    return orientation if isinstance(orientation, int) and 1 <= orientation <= 8 else 1


def upright_size(image: Image.Image) -> tuple[int, int]:
    """Width and height of an opened image as shown upright (header_orientation
    applied), never decoding the pixels."""
    width, height = image.size
    return (height, width) if header_orientation(image) in _QUARTER_TURNS else (width, height)


def _describe(source: ImageSource) -> str:
    return str(source) if isinstance(source, str | Path) else "uploaded image"


def load_image(
    source: ImageSource,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    reduce_to: tuple[int, int] | None = None,
) -> LoadedImage:
    """Decode ``source`` to RGB with EXIF orientation applied.

    ``reduce_to`` (width, height) lets JPEG decode at 1/2, 1/4 or 1/8 scale when that
    still covers the requested size, which is several times faster than a full decode.
    Raises ImageError with a one-line reason for anything that is not a usable image.
    """
    name = _describe(source)
    if (isinstance(source, bytes) and not source) or (
        isinstance(source, str | Path)
        and Path(source).is_file()
        and Path(source).stat().st_size == 0
    ):
        raise ImageError(f"{name}: empty file (0 bytes)")
    stream: BinaryIO | str | Path = io.BytesIO(source) if isinstance(source, bytes) else source
    try:
        with warnings.catch_warnings():
            # Pillow warns above its own ~89 Mpx limit; ``max_pixels`` below is the limit
            # that counts (Pillow still refuses anything above twice its limit).
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            image: Image.Image = Image.open(stream)
            width, height = image.size
            if width * height > max_pixels:
                raise ImageError(
                    f"{name}: {width}x{height} px exceeds the limit of {max_pixels:,} pixels "
                    "(possible decompression bomb)"
                )
            orientation = header_orientation(image)
            if orientation in _QUARTER_TURNS:
                width, height = height, width
            if reduce_to is not None:
                target = reduce_to if orientation not in _QUARTER_TURNS else reduce_to[::-1]
            if reduce_to is not None and image.format == "JPEG":
                image.draft("RGB", target)
            image.load()
            reduced = None
            if reduce_to is not None and image.format != "JPEG":
                reduced = _reduce_early(image, target)
            if reduced is not None:
                image.close()
                image = reduced
            if orientation in _TRANSPOSE:
                # The orientation read with the header (the reduced copy carries no EXIF).
                image = image.transpose(_TRANSPOSE[orientation])
    except ImageError:
        raise
    except FileNotFoundError as exc:
        raise ImageError(f"{name}: file not found") from exc
    except IsADirectoryError as exc:
        raise ImageError(f"{name}: is a directory, not an image") from exc
    except UnidentifiedImageError as exc:
        raise ImageError(f"{name}: not an image file (unrecognised format)") from exc
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise ImageError(f"{name}: too many pixels (decompression bomb): {exc}") from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise ImageError(f"{name}: corrupt or truncated image ({exc})") from exc
    return LoadedImage(image=to_rgb(image), width=width, height=height)


def _reduce_early(image: Image.Image, target: tuple[int, int]) -> Image.Image | None:
    """A copy shrunk by the largest whole factor that still covers ``target``, made
    before anything else copies the image (orientation, mode conversion), so that a
    large photo is held at full size once; None when it is small enough already. For
    formats without scaled decoding (PNG, TIFF...): a JPEG is near the target after
    ``draft``."""
    factor = min(image.width // max(1, target[0]), image.height // max(1, target[1]))
    if factor < 2:
        return None
    if image.mode == "P":
        image = to_rgb(image)  # reduce() cannot average palette indices
    try:
        return image.reduce(factor)
    except ValueError:  # a mode reduce() does not handle: convert at full size
        return to_rgb(image).reduce(factor)


def to_rgb(image: Image.Image) -> Image.Image:
    """Convert any Pillow mode to 8-bit RGB; transparency is flattened onto black."""
    mode = image.mode
    if mode == "RGB":
        return image
    if mode.startswith("I;16") or mode in ("I", "F"):
        values = np.asarray(image, dtype=np.float64)
        if mode != "F":
            # 16-bit and 32-bit integer images: scale the full 16-bit range to 8 bits.
            values = values / 257.0
        grey = np.clip(values, 0, 255).astype(np.uint8)
        return Image.fromarray(grey).convert("RGB")
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in image.info):
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (0, 0, 0, 255))
        return Image.alpha_composite(background, rgba).convert("RGB")
    return image.convert("RGB")


def find_images(root: str | Path) -> list[Path]:
    """Image files under ``root`` (recursively), sorted, hidden files skipped."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(
        path
        for path in root.rglob("*")
        if path.is_file()
        and path.suffix.lower() in IMAGE_SUFFIXES
        and not any(part.startswith(".") for part in path.relative_to(root).parts)
    )
