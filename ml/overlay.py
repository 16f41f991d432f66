"""Draw a prediction over its photo: cells tinted by class, labelled, with a legend.

Colours come from the Okabe-Ito palette (``ml.palette``). Background cells get only a
faint grey tint so the seagrass stands out, as in the paper's figures.
"""

from __future__ import annotations

from collections.abc import Sequence

from PIL import Image, ImageDraw, ImageFont

from ml.image_prediction import ImagePrediction
from ml.palette import (
    BACKGROUND_HEX,
    OKABE_ITO_HEX,
    default_colours,
    hex_to_rgb,
    is_background,
)

RGB = tuple[int, int, int]

OKABE_ITO: tuple[RGB, ...] = tuple(hex_to_rgb(colour) for colour in OKABE_ITO_HEX)
BACKGROUND_COLOUR: RGB = hex_to_rgb(BACKGROUND_HEX)
# Overlays of small photos are upscaled so the cell text stays readable.
MIN_OVERLAY_WIDTH = 640


def default_palette(classes: Sequence[str]) -> list[RGB]:
    """Grey for background classes, Okabe-Ito colours in order for the others."""
    return [hex_to_rgb(colour) for colour in default_colours(classes)]


def short_names(classes: Sequence[str]) -> list[str]:
    """The shortest unique prefixes (at least one letter): Ferny -> F, Fish -> Fi."""
    names: list[str] = []
    for name in classes:
        for length in range(1, len(name) + 1):
            prefix = name[:length]
            if not any(
                other != name and other[:length].lower() == prefix.lower() for other in classes
            ):
                break
        names.append(prefix or "?")
    return names


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def render_overlay(
    image: Image.Image,
    prediction: ImagePrediction,
    *,
    palette: Sequence[RGB] | None = None,
    opacity: float = 0.45,
    min_width: int = MIN_OVERLAY_WIDTH,
) -> Image.Image:
    """The photo with each grid cell tinted by its predicted class and labelled.

    ``image`` may be smaller than the photo the prediction refers to (decoded at
    reduced scale); cell boxes are scaled to it. Returns an RGB image with a legend
    strip below the photo.
    """
    colours = list(palette) if palette is not None else default_palette(prediction.classes)
    if len(colours) < len(prediction.classes):
        raise ValueError(f"palette has {len(colours)} colours for {len(prediction.classes)}")
    if not 0.0 <= opacity <= 1.0:
        raise ValueError(f"opacity must be between 0 and 1, got {opacity}")
    base = image.convert("RGB")
    if base.width < min_width:
        factor = min_width / base.width
        base = base.resize(
            (min_width, max(1, round(base.height * factor))), Image.Resampling.LANCZOS
        )
    sx = base.width / prediction.width
    sy = base.height / prediction.height
    cell_w = base.width / prediction.cols
    cell_h = base.height / prediction.rows
    font_size = max(10, round(min(cell_w, cell_h) / 4.5))
    font = _font(font_size)
    stroke = max(1, font_size // 8)
    short = short_names(prediction.classes)

    layer = Image.new("RGBA", base.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    labels = prediction.labels
    line = max(1, round(min(cell_w, cell_h) / 60))
    for index, cell in enumerate(prediction.cells):
        label = int(labels[index])
        box = (
            round(cell.x * sx),
            round(cell.y * sy),
            round((cell.x + cell.w) * sx) - 1,
            round((cell.y + cell.h) * sy) - 1,
        )
        background = is_background(prediction.classes[label])
        alpha = round(255 * opacity * (0.35 if background else 1.0))
        draw.rectangle(box, fill=(*colours[label], alpha), outline=(255, 255, 255, 160), width=line)
    tinted = Image.alpha_composite(base.convert("RGBA"), layer)

    text = ImageDraw.Draw(tinted)
    for index, cell in enumerate(prediction.cells):
        label = int(labels[index])
        confidence = float(prediction.probs[index, label])
        centre = ((cell.x + cell.w / 2) * sx, (cell.y + cell.h / 2) * sy)
        text.text(
            centre,
            f"{short[label]}\n{confidence:.2f}",
            font=font,
            fill=(255, 255, 255),
            anchor="mm",
            align="center",
            stroke_width=stroke,
            stroke_fill=(0, 0, 0),
        )
    return _with_legend(tinted.convert("RGB"), prediction.classes, short, colours, font_size)


def _with_legend(
    image: Image.Image,
    classes: Sequence[str],
    short: Sequence[str],
    colours: Sequence[RGB],
    font_size: int,
) -> Image.Image:
    size = max(12, round(font_size * 0.8))
    font = _font(size)
    pad = size // 2
    strip_h = size + 2 * pad
    out = Image.new("RGB", (image.width, image.height + strip_h), (255, 255, 255))
    out.paste(image, (0, 0))
    draw = ImageDraw.Draw(out)
    x = pad
    y = image.height + pad
    for name, letter, colour in zip(classes, short, colours, strict=False):
        draw.rectangle((x, y, x + size, y + size), fill=colour, outline=(0, 0, 0))
        caption = f"{letter} = {name}"
        draw.text(
            (x + size + pad // 2, y + size / 2), caption, font=font, fill=(0, 0, 0), anchor="lm"
        )
        x += size + pad + round(draw.textlength(caption, font=font)) + 2 * pad
    return out
