"""Survey composites of real photographic textures, with true cell labels.

The procedural survey of ``ml.synthetic`` draws its own textures; models learn those
quickly and say little about photographs. Here every cell is a crop of a real photo
that scikit-image ships inside its wheel (nothing is downloaded):

============  ======================================  ==================================
texture       source photo (``skimage.data``)         licence (as scikit-image states)
============  ======================================  ==================================
Strappy       ``grass``, stretched 2x along the blades  CC0 (DeviantArt, linolafett)
Ferny         ``grass``, turned 90 degrees, 2x finer    CC0 (DeviantArt, linolafett)
Rounded       ``coins`` (round shapes on a plain bed)   no known copyright restrictions
                                                        (Brooklyn Museum collection)
gravel        ``gravel``                                CC0 (CC0Textures, Gravel04)
sand          ``gravel``, 2x finer and blurred          CC0 (CC0Textures, Gravel04)
rubble        ``brick``                                 CC0 (CC0Textures, Bricks25)
murky water   ``hubble_deep_field``                     public domain (NASA)
============  ======================================  ==================================

Each image has one kind of seabed for all its background cells. A seagrass image's
seagrass cells form one connected patch of meadow (a share of the grid drawn from
``seagrass_share``); every cell is tinted (green for plants, sand and grey tones for
the seabed, with random jitter) and the whole image gets a water colour cast and haze,
so colour alone does not give the answer. Cells show the same field of view at any
``cell_px``: a 192 px cell is the 96 px one at twice the resolution, which lets a
benchmark ask what predicting at a higher resolution buys.

Layout (as ``ml.synthetic.make_survey``): ``OUT/images/<Class>/img_NNNN.png`` (the
folder is the image-level label), ``OUT/cells.csv`` (``image,row,col,label``) and
``OUT/SOURCES.txt`` (the table above). Use it from another benchmark with
``make_photographic_survey``, or write one from the shell::

    .venv/bin/python -m bench.photographic /tmp/photo-train --images 64 --cell-px 96
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageFilter

from bench.survey_cli import survey_main
from ml.grid import grid_cells, validate_grid
from ml.labels import CellLabel, write_cell_labels
from ml.synthetic import SyntheticSurvey

CLASSES: tuple[str, ...] = ("Background", "Ferny", "Rounded", "Strappy")
# Texture pixels per output pixel at a 96 px cell: a cell shows 192 px of its photo.
FIELD_OF_VIEW_PX = 192
REFERENCE_CELL_PX = 96

Rng = np.random.Generator


@dataclass(frozen=True)
class Texture:
    """A greyscale photo to crop cells from, and the RGB tint that colours it."""

    name: str
    pixels: np.ndarray  # (H, W) float32 in 0..1
    tint: tuple[float, float, float]
    # Whether a crop may be turned by 90 degrees (blades keep their direction).
    rotate: bool = True


def _grey(array: np.ndarray) -> np.ndarray:
    if array.ndim == 3:
        array = array[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return np.asarray(array, dtype=np.float32) / 255.0


def _rescaled(pixels: np.ndarray, fx: float, fy: float, blur: float = 0.0) -> np.ndarray:
    image = Image.fromarray(np.uint8(np.clip(pixels * 255, 0, 255)))
    size = (max(1, round(image.width * fx)), max(1, round(image.height * fy)))
    image = image.resize(size, Image.Resampling.BICUBIC)
    if blur:
        image = image.filter(ImageFilter.GaussianBlur(blur))
    return np.asarray(image, dtype=np.float32) / 255.0


def _tiled(pixels: np.ndarray, times: int) -> np.ndarray:
    """The photo mirrored into a ``times x times`` mosaic (seamless, same grain)."""
    row = np.concatenate([pixels if i % 2 == 0 else pixels[:, ::-1] for i in range(times)], 1)
    return np.concatenate([row if i % 2 == 0 else row[::-1] for i in range(times)], 0)


@lru_cache(maxsize=1)
def textures() -> dict[str, Texture]:
    """Every texture, keyed by name; decoded once per process."""
    from skimage import data  # a dev dependency: only benchmarks need the photos

    grass = _grey(data.grass())
    gravel = _grey(data.gravel())
    coins = _grey(data.coins())
    return {
        "Strappy": Texture("Strappy", _rescaled(grass, 1.0, 2.0), (0.45, 0.72, 0.35), False),
        "Ferny": Texture(
            "Ferny", _tiled(_rescaled(grass.T, 0.5, 0.5), 2), (0.55, 0.66, 0.28), False
        ),
        "Rounded": Texture("Rounded", coins, (0.42, 0.68, 0.42)),
        "gravel": Texture("gravel", gravel, (0.74, 0.70, 0.60)),
        "sand": Texture("sand", _tiled(_rescaled(gravel, 0.5, 0.5, 1.5), 2), (0.92, 0.86, 0.70)),
        "rubble": Texture("rubble", _grey(data.brick()), (0.62, 0.60, 0.52)),
        "murky water": Texture("murky water", _grey(data.hubble_deep_field()), (0.40, 0.62, 0.66)),
    }


BACKGROUNDS: tuple[str, ...] = ("gravel", "sand", "rubble", "murky water")

SOURCES = """Textures are crops of photos shipped inside the scikit-image wheel (skimage.data):
Strappy, Ferny: skimage.data.grass (DeviantArt, linolafett, Grass-01), CC0
Rounded: skimage.data.coins (Brooklyn Museum collection), no known copyright restrictions
gravel, sand: skimage.data.gravel (CC0Textures, Gravel04), CC0
rubble: skimage.data.brick (CC0Textures, Bricks25), CC0
murky water: skimage.data.hubble_deep_field (NASA), public domain
"""


def _cell_pixels(rng: Rng, texture: Texture, cell_px: int) -> np.ndarray:
    """(cell_px, cell_px, 3) float RGB: a random crop of ``texture``, tinted."""
    zoom = float(rng.uniform(0.8, 1.25))
    height, width = texture.pixels.shape
    side = min(height, width, round(FIELD_OF_VIEW_PX * zoom))
    y = int(rng.integers(0, height - side + 1))
    x = int(rng.integers(0, width - side + 1))
    crop = texture.pixels[y : y + side, x : x + side]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    if texture.rotate:
        crop = np.rot90(crop, int(rng.integers(0, 4)))
    image = Image.fromarray(np.uint8(np.clip(crop * 255, 0, 255)))
    grey = np.asarray(image.resize((cell_px, cell_px), Image.Resampling.BILINEAR), np.float32)
    contrast = float(rng.uniform(0.8, 1.2))
    grey = np.clip((grey / 255.0 - 0.5) * contrast + 0.5, 0.0, 1.0)
    tint = np.asarray(texture.tint, np.float32) * rng.uniform(0.88, 1.12, 3).astype(np.float32)
    return grey[..., None] * tint * 1.3


def _meadow(rng: Rng, rows: int, cols: int, share: float) -> np.ndarray:
    """Boolean (rows, cols): one connected patch of seagrass cells, grown from a seed."""
    count = min(rows * cols, max(1, round(share * rows * cols)))
    mask = np.zeros((rows, cols), dtype=bool)
    mask[int(rng.integers(rows)), int(rng.integers(cols))] = True
    while mask.sum() < count:
        grown = mask.copy()
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        frontier = np.argwhere(grown & ~mask)
        row, col = frontier[int(rng.integers(len(frontier)))]
        mask[row, col] = True
    return mask


def _water(rng: Rng, image: np.ndarray) -> np.ndarray:
    """A colour cast and a haze of water over the whole image."""
    cast = np.array([rng.uniform(0.7, 0.95), rng.uniform(0.9, 1.05), rng.uniform(0.95, 1.15)])
    haze = float(rng.uniform(0.05, 0.3))
    water = np.array([0.2, 0.45, 0.5]) * rng.uniform(0.8, 1.2, 3)
    return (image * cast * (1.0 - haze) + haze * water).astype(np.float32)


def render_image(
    rng: Rng, class_name: str, rows: int, cols: int, cell_px: int
) -> tuple[Image.Image, np.ndarray]:
    """One composite and its (rows, cols) mask of seagrass cells."""
    if class_name == CLASSES[0]:
        mask = np.zeros((rows, cols), dtype=bool)
    else:
        mask = _meadow(rng, rows, cols, float(rng.uniform(0.3, 0.8)))
    found = textures()
    seabed = found[BACKGROUNDS[int(rng.integers(len(BACKGROUNDS)))]]
    canvas = np.zeros((rows * cell_px, cols * cell_px, 3), dtype=np.float32)
    for cell in grid_cells(cols * cell_px, rows * cell_px, rows, cols):
        texture = found[class_name] if mask[cell.row, cell.col] else seabed
        canvas[cell.y : cell.y + cell.h, cell.x : cell.x + cell.w] = _cell_pixels(
            rng, texture, cell_px
        )
    pixels = np.uint8(np.clip(_water(rng, canvas) * 255, 0, 255))
    return Image.fromarray(pixels), mask


def make_photographic_survey(
    out_dir: str | Path,
    *,
    images: int,
    seed: int = 0,
    rows: int = 5,
    cols: int = 8,
    cell_px: int = REFERENCE_CELL_PX,
    classes: tuple[str, ...] = CLASSES,
    on_image: Callable[[int, int], None] | None = None,
) -> SyntheticSurvey:
    """Write ``images`` composites (image ``i`` of class ``classes[i % len]``) and cells.

    The same ``seed`` and index give the same scene at any ``cell_px``.
    """
    validate_grid(rows, cols)
    unknown = [name for name in classes if name not in CLASSES]
    if unknown or classes[0] != CLASSES[0]:
        raise ValueError(f"classes must start with {CLASSES[0]} and come from {CLASSES}")
    if images < 1 or cell_px < 16:
        raise ValueError(f"need at least 1 image and 16 px cells, got {images}, {cell_px}")
    out_dir = Path(out_dir)
    root = out_dir / "images"
    root.mkdir(parents=True, exist_ok=False)
    (out_dir / "SOURCES.txt").write_text(SOURCES, encoding="utf-8")
    cells = grid_cells(cols * cell_px, rows * cell_px, rows, cols)
    labels: list[CellLabel] = []
    keys: list[str] = []
    for index in range(images):
        name = classes[index % len(classes)]
        image, mask = render_image(np.random.default_rng([seed, index]), name, rows, cols, cell_px)
        key = f"{name}/img_{index:04d}.png"
        (root / name).mkdir(exist_ok=True)
        image.save(root / key, format="PNG", compress_level=1)
        keys.append(key)
        labels.extend(
            CellLabel(key, c.row, c.col, name if mask[c.row, c.col] else classes[0]) for c in cells
        )
        if on_image is not None:
            on_image(index + 1, images)
    return SyntheticSurvey(
        root=root,
        cells_csv=write_cell_labels(out_dir / "cells.csv", labels),
        classes=tuple(classes),
        rows=rows,
        cols=cols,
        image_keys=tuple(keys),
    )


def main(argv: list[str] | None = None) -> int:
    return survey_main(argv, __doc__.splitlines()[0], make_photographic_survey, REFERENCE_CELL_PX)


if __name__ == "__main__":
    raise SystemExit(main())
