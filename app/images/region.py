"""Region crops of an original photo at a requested scale, for zooming on the review
screen past what the display-size copy shows.

Coordinates are in the photo's own pixels after EXIF rotation (the same frame as the
patch grid). A crop is never enlarged: at most one output pixel per source pixel, so
the finest zoom shows the original's own pixels. JPEG sources decode at 1/2, 1/4 or
1/8 scale when the requested scale allows it, which keeps zoomed-out crops cheap.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

from fastapi import HTTPException
from PIL import Image as PILImage

from app.storage.base import Storage
from ml.imageio import load_image

# The longest side of a crop the server renders: about two 4K screens' width, far more
# than a review viewport needs, and a bounded cost per request.
MAX_REGION_SIDE = 4096
REGION_JPEG_QUALITY = 90


@dataclass(frozen=True)
class Region:
    """A box of the photo (source pixels) and the output width it is scaled to."""

    x: int
    y: int
    w: int
    h: int
    width: int

    @property
    def height(self) -> int:
        return max(1, round(self.h * self.width / self.w))

    @property
    def scale(self) -> float:
        """Output pixels per source pixel (1.0 = native resolution)."""
        return self.width / self.w


def check_region(
    image_width: int, image_height: int, x: int, y: int, w: int, h: int, width: int | None
) -> Region:
    """The region, or 422 saying what is out of range. ``width`` defaults to the
    region's own width (native scale), capped at MAX_REGION_SIDE."""
    if x + w > image_width or y + h > image_height:
        raise HTTPException(
            422,
            f"region x={x} y={y} w={w} h={h} lies outside the {image_width}x{image_height} "
            "photo (x + w must be at most its width, y + h at most its height)",
        )
    if width is None:
        width = min(w, MAX_REGION_SIDE)
    if width > w:
        raise HTTPException(
            422, f"width {width} exceeds the region's width {w}: crops are never enlarged"
        )
    region = Region(x, y, w, h, width)
    if region.height > MAX_REGION_SIDE:
        raise HTTPException(
            422,
            f"the crop would be {region.width}x{region.height} px; its sides may be at most "
            f"{MAX_REGION_SIDE} px (ask for a smaller width)",
        )
    return region


def render_region(storage: Storage, key: str, region: Region, photo_size: tuple[int, int]) -> bytes:
    """JPEG bytes of ``region`` of the stored photo ``key`` (``photo_size`` after EXIF
    rotation) at ``region.width``.

    Raises ObjectNotFound when the file is missing and ml.errors.ImageError when it is
    not a decodable image.
    """
    reduce_to = None
    if region.scale < 1.0:
        # The smallest whole-photo decode that still holds the region at its scale.
        reduce_to = (
            math.ceil(photo_size[0] * region.scale),
            math.ceil(photo_size[1] * region.scale),
        )
    source = storage.local_path(key)
    if source is not None:
        loaded = load_image(source, reduce_to=reduce_to)
    else:
        with storage.open(key) as handle:
            loaded = load_image(handle.read(), reduce_to=reduce_to)
    photo = loaded.image
    # The decode may be smaller than the photo (draft scale): map the box onto it.
    fx = photo.width / loaded.width
    fy = photo.height / loaded.height
    left, top = round(region.x * fx), round(region.y * fy)
    box = (
        left,
        top,
        max(left + 1, round((region.x + region.w) * fx)),
        max(top + 1, round((region.y + region.h) * fy)),
    )
    crop = photo.crop(box)
    photo.close()
    if crop.size != (region.width, region.height):
        crop = crop.resize((region.width, region.height), PILImage.Resampling.LANCZOS)
    out = io.BytesIO()
    crop.save(out, format="JPEG", quality=REGION_JPEG_QUALITY)
    return out.getvalue()
