"""A hard survey: what real seagrass photos have and the other benches lack.

The photographic bench (``bench.photographic``) fills every grid cell with one texture,
square to the camera. Real survey photos are harder, and this survey has all of it,
with true cell labels:

- **Meadow edges that ignore the grid.** Meadows and seabed are drawn on the ground as
  smooth, ragged shapes; a cell's true label is the class covering most of it, so many
  cells are mixed (``purity``, the majority's share of the cell, is kept per cell).
- **A second morphotype inside some meadows.** Half the seagrass images hold a patch
  of another seagrass class inside the meadow (a sixth to two fifths of it); the
  image's tag names the dominant class, so image tags are noisy at the cell level.
- **An oblique camera.** The ground is seen through a perspective: texture shrinks
  toward the top of the photo and haze grows with distance; in some photos the
  seabed fades into open water above a sloping line (cells there are Background).
  Caustic light plays over the bottom, the corners are vignetted, the water casts
  strong and varied colours (red is absorbed first), and photos are blurred, noisy
  and saved as JPEG at phone-camera qualities (45-90).
- **Textures no other bench uses**, all shipped inside package wheels (nothing is
  downloaded): see ``SOURCES``.

Layout (as the other benches): ``OUT/images/<Class>/img_NNNN.jpg`` (the folder is the
image's tag), ``OUT/cells.csv`` (``image,row,col,label``), ``OUT/cell_cases.csv`` (per
cell: purity, whether the cell is a minority morphotype, the image's tag) and
``OUT/image_cases.csv`` (per image: the red cast, open water, far haze, blur, JPEG
quality, tilt), and ``OUT/SOURCES.txt``::

    .venv/bin/python -m bench.hard_survey /tmp/hard-train --images 64
"""

from __future__ import annotations

import csv
import io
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
SEAGRASS: tuple[str, ...] = CLASSES[1:]
CELL_PX = 96  # rendering scale; other sizes are resized from it
WATER = -1  # open water in the label map: Background in the cells

SOURCES = """Textures are crops of photos shipped inside package wheels:
Strappy: scikit-image, skimage.data.camera (the lawn), CC0 by the photographer (Lav Varshney)
Ferny: scikit-learn, sklearn.datasets.load_sample_image("china.jpg") (the trees),
  CC BY 2.0, "Some rights reserved by danielbuechele" (flickr.com/photos/danielbuechele)
Rounded: scikit-learn, sklearn.datasets.load_sample_image("flower.jpg") (the petals),
  CC BY 2.0, as scikit-learn credits it (flickr.com/photos/vultilion)
rippled sand: scikit-image, skimage.data.coffee (the wood grain), CC0 by the photographer
  (Rachel Michetti)
silt: scikit-image, skimage.data.chelsea (the fur, blurred), CC0 by the photographer
  (Stefan van der Walt)
rubble: scikit-image, skimage.data.immunohistochemistry, no known copyright restrictions
  (Center for Microscopy And Molecular Imaging)
"""

Rng = np.random.Generator


@dataclass(frozen=True)
class Texture:
    """A greyscale photo crop, its tint, and how many photo pixels a ground pixel shows."""

    name: str
    pixels: np.ndarray  # (H, W) float32 in 0..1
    tint: tuple[float, float, float]
    scale: float
    rotate: bool = True  # blades keep their direction


def _grey(array: np.ndarray) -> np.ndarray:
    if array.ndim == 3:
        array = array[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    return np.asarray(array, dtype=np.float32) / 255.0


def _crop(array: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, x1, y1 = box
    return array[y0:y1, x0:x1]


def _stretched(pixels: np.ndarray, fx: float, fy: float, blur: float = 0.0) -> np.ndarray:
    image = Image.fromarray(np.uint8(np.clip(pixels * 255, 0, 255)))
    image = image.resize(
        (round(image.width * fx), round(image.height * fy)), Image.Resampling.BICUBIC
    )
    if blur:
        image = image.filter(ImageFilter.GaussianBlur(blur))
    return np.asarray(image, dtype=np.float32) / 255.0


@lru_cache(maxsize=1)
def textures() -> dict[str, Texture]:
    """Every texture, keyed by name; decoded once per process."""
    # Dev dependencies: only benchmarks need the photos.
    from skimage import data
    from sklearn.datasets import load_sample_image

    china = _grey(load_sample_image("china.jpg"))
    flower = _grey(load_sample_image("flower.jpg"))
    return {
        "Strappy": Texture(
            "Strappy",
            _stretched(_crop(_grey(data.camera()), (405, 360, 512, 512)), 1.0, 2.0),
            (0.47, 0.70, 0.36),
            1.0,
            rotate=False,
        ),
        "Ferny": Texture("Ferny", _crop(china, (470, 290, 640, 427)), (0.52, 0.68, 0.32), 1.0),
        "Rounded": Texture("Rounded", _crop(flower, (240, 110, 420, 300)), (0.45, 0.66, 0.40), 1.2),
        "rippled sand": Texture(
            "rippled sand",
            _crop(_grey(data.coffee()), (420, 240, 600, 400)),
            (0.86, 0.78, 0.62),
            1.0,
        ),
        "silt": Texture(
            "silt",
            _stretched(_crop(_grey(data.chelsea()), (0, 130, 110, 300)), 1.0, 1.0, 1.2),
            (0.70, 0.66, 0.55),
            1.0,
        ),
        "rubble": Texture("rubble", _grey(data.immunohistochemistry()), (0.62, 0.60, 0.52), 1.6),
    }


SEABEDS: tuple[str, ...] = ("rippled sand", "silt", "rubble")


def _mirror_tiled(pixels: np.ndarray, height: int, width: int) -> np.ndarray:
    """``pixels`` mirrored into a seamless mosaic of at least ``height x width``."""
    reps_y = -(-height // pixels.shape[0]) + 1
    reps_x = -(-width // pixels.shape[1]) + 1
    row = np.concatenate([pixels if i % 2 == 0 else pixels[:, ::-1] for i in range(reps_x)], 1)
    return np.concatenate([row if i % 2 == 0 else row[::-1] for i in range(reps_y)], 0)


def _layer(rng: Rng, texture: Texture, height: int, width: int) -> np.ndarray:
    """(height, width, 3) float RGB: the texture tinted, laid over the whole ground."""
    pixels = texture.pixels
    if texture.rotate and rng.random() < 0.5:
        pixels = pixels.T
    if rng.random() < 0.5:
        pixels = pixels[:, ::-1]
    scale = texture.scale * float(rng.uniform(0.8, 1.25))
    need_h, need_w = round(height * scale) + 2, round(width * scale) + 2
    mosaic = _mirror_tiled(pixels, need_h, need_w)
    y = int(rng.integers(0, mosaic.shape[0] - need_h + 1))
    x = int(rng.integers(0, mosaic.shape[1] - need_w + 1))
    crop = Image.fromarray(np.uint8(np.clip(mosaic[y : y + need_h, x : x + need_w] * 255, 0, 255)))
    grey = np.asarray(crop.resize((width, height), Image.Resampling.BILINEAR), np.float32) / 255
    contrast = float(rng.uniform(0.75, 1.25))
    grey = np.clip((grey - grey.mean()) * contrast + 0.5, 0.0, 1.0)
    tint = np.asarray(texture.tint, np.float32) * rng.uniform(0.85, 1.15, 3).astype(np.float32)
    return grey[..., None] * tint * 1.3


def _field(rng: Rng, height: int, width: int, blob_px: float) -> np.ndarray:
    """A smooth random field with ragged detail, (height, width) float."""

    def noise(step: float) -> np.ndarray:
        small = rng.standard_normal((max(2, round(height / step)), max(2, round(width / step))))
        image = Image.fromarray(small.astype(np.float32), mode="F")
        return np.asarray(image.resize((width, height), Image.Resampling.BICUBIC))

    return noise(blob_px) + 0.35 * noise(blob_px / 4) + 0.1 * noise(blob_px / 16)


def _share_mask(field: np.ndarray, share: float) -> np.ndarray:
    return field > np.quantile(field, 1.0 - share)


def _homography(src: np.ndarray, dst: np.ndarray) -> tuple[float, ...]:
    """PIL PERSPECTIVE coefficients mapping output points ``src`` to input ``dst``."""
    rows = []
    rhs = []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        rows.append([x, y, 1, 0, 0, 0, -u * x, -u * y])
        rows.append([0, 0, 0, x, y, 1, -v * x, -v * y])
        rhs.extend([u, v])
    return tuple(float(c) for c in np.linalg.solve(np.array(rows), np.array(rhs)))


def _seen_obliquely(
    ground: np.ndarray, labels: np.ndarray, width: int, height: int, tilt: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ground (RGB and labels) as a tilted camera sees it: the far edge (the top of
    the photo) takes in ``tilt`` times the ground width of the near edge."""
    ground_h, ground_w = labels.shape
    near = (ground_w - width) / 2
    coefficients = _homography(
        np.array([[0, 0], [width, 0], [0, height], [width, height]], float),
        np.array([[0, 0], [ground_w, 0], [near, ground_h], [near + width, ground_h]], float),
    )
    size = (width, height)
    channels = [
        np.asarray(
            Image.fromarray(ground[..., c], mode="F").transform(
                size, Image.Transform.PERSPECTIVE, coefficients, Image.Resampling.BILINEAR
            )
        )
        for c in range(3)
    ]
    seen = Image.fromarray(labels.astype(np.int32), mode="I").transform(
        size, Image.Transform.PERSPECTIVE, coefficients, Image.Resampling.NEAREST
    )
    return np.stack(channels, -1), np.asarray(seen).astype(np.int64)


def _caustics(rng: Rng, height: int, width: int) -> np.ndarray:
    """Bright wavering lines of sunlight focused by the surface, 0..1."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    light = np.zeros((height, width), np.float32)
    wobble = _field(rng, height, width, 80.0) * 25.0
    for _ in range(3):
        angle = float(rng.uniform(0, np.pi))
        period = float(rng.uniform(30, 80))
        phase = float(rng.uniform(0, 2 * np.pi))
        along = (np.cos(angle) * x + np.sin(angle) * y + wobble) * (2 * np.pi / period)
        light += (1.0 - np.abs(np.sin(along + phase))) ** 8
    return np.clip(light, 0.0, 1.0)


@dataclass(frozen=True)
class ImageCase:
    """What makes one photo hard, kept beside the cells for per-case scores."""

    red_cast: float
    open_water: bool
    far_haze: float
    blur: float
    jpeg_quality: int
    tilt: float


def render_image(
    rng: Rng, tag: str, rows: int, cols: int
) -> tuple[Image.Image, np.ndarray, ImageCase]:
    """One photo at ``CELL_PX`` cells and its label map (class index per pixel)."""
    width, height = cols * CELL_PX, rows * CELL_PX
    tilt = float(rng.uniform(1.4, 2.4))
    ground_w, ground_h = round(width * tilt), round(height * (1 + tilt) / 2)
    found = textures()
    labels = np.zeros((ground_h, ground_w), np.int64)
    seabed_names = list(rng.choice(SEABEDS, size=2, replace=False))
    ground = _layer(rng, found[seabed_names[0]], ground_h, ground_w)
    if rng.random() < 0.5:
        second = _share_mask(_field(rng, ground_h, ground_w, 150.0), float(rng.uniform(0.2, 0.5)))
        ground[second] = _layer(rng, found[seabed_names[1]], ground_h, ground_w)[second]
    if tag != CLASSES[0]:
        meadow = _share_mask(_field(rng, ground_h, ground_w, 120.0), float(rng.uniform(0.35, 0.8)))
        labels[meadow] = CLASSES.index(tag)
        ground[meadow] = _layer(rng, found[tag], ground_h, ground_w)[meadow]
        if rng.random() < 0.5:
            other = str(rng.choice([name for name in SEAGRASS if name != tag]))
            inside = _field(rng, ground_h, ground_w, 70.0)
            patch = meadow & (inside > np.quantile(inside[meadow], 1 - rng.uniform(0.15, 0.4)))
            labels[patch] = CLASSES.index(other)
            ground[patch] = _layer(rng, found[other], ground_h, ground_w)[patch]
    ground = (
        ground
        * (1.0 + float(rng.uniform(0.0, 0.5)) * _caustics(rng, ground_h, ground_w))[..., None]
    )
    light = 1.0 + 0.25 * np.tanh(_field(rng, ground_h, ground_w, 200.0))
    ground = (ground * light[..., None]).astype(np.float32)
    pixels, seen = _seen_obliquely(ground, labels, width, height, tilt)

    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    distance = 1.0 - y / height  # 0 at the near (bottom) edge, 1 at the far edge
    water = np.array([0.12, 0.42, 0.48]) * rng.uniform(0.7, 1.3, 3)
    near_haze, far_haze = float(rng.uniform(0.03, 0.2)), float(rng.uniform(0.35, 0.85))
    haze = near_haze + (far_haze - near_haze) * distance**1.5
    open_water = bool(rng.random() < 0.35)
    if open_water:
        line = height * rng.uniform(0.1, 0.3) + rng.uniform(-0.25, 0.25) * (x - width / 2)
        above = y < line
        haze = np.where(above, 1.0, haze)
        seen = np.where(above, WATER, seen)
    pixels = pixels * (1 - haze[..., None]) + haze[..., None] * water * (
        0.8 + 0.4 * distance[..., None]
    )
    red_cast = float(rng.uniform(0.35, 0.95))
    cast = np.array([red_cast, rng.uniform(0.75, 1.1), rng.uniform(0.85, 1.35)])
    pixels = pixels * cast
    radius = ((x - width / 2) / (width / 2)) ** 2 + ((y - height / 2) / (height / 2)) ** 2
    pixels = pixels * (1.0 - float(rng.uniform(0.1, 0.5)) * radius / 2)[..., None]
    pixels = pixels + rng.normal(0.0, float(rng.uniform(0.005, 0.03)), pixels.shape)
    image = Image.fromarray(np.uint8(np.clip(pixels * 255, 0, 255)))
    blur = float(rng.uniform(0.0, 1.6))
    if blur > 0.3:
        image = image.filter(ImageFilter.GaussianBlur(blur))
    quality = int(rng.integers(45, 91))
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=quality)
    case = ImageCase(
        round(red_cast, 3), open_water, round(far_haze, 3), round(blur, 2), quality, round(tilt, 2)
    )
    return Image.open(io.BytesIO(buffer.getvalue())), seen, case


def _render_dominated(
    seed: int, index: int, tag: str, rows: int, cols: int
) -> tuple[Image.Image, np.ndarray, ImageCase]:
    """``render_image`` drawn again until the tag's class covers more of the photo than
    any other seagrass class (the perspective can enlarge a near minority patch)."""
    for attempt in range(20):
        image, seen, case = render_image(
            np.random.default_rng([seed, index, attempt]), tag, rows, cols
        )
        counts = np.bincount(seen[seen > 0].ravel(), minlength=len(CLASSES))
        if tag == CLASSES[0] or counts.argmax() == CLASSES.index(tag):
            return image, seen, case
    raise RuntimeError(f"no scene for image {index} where {tag} dominates")


def cell_majorities(seen: np.ndarray, rows: int, cols: int) -> list[tuple[int, int, int, float]]:
    """(row, col, majority class index, its share of the cell) for every cell; open
    water counts as Background."""
    height, width = seen.shape
    out = []
    for cell in grid_cells(width, height, rows, cols):
        block = seen[cell.y : cell.y + cell.h, cell.x : cell.x + cell.w]
        counts = np.bincount(np.where(block == WATER, 0, block).ravel(), minlength=len(CLASSES))
        winner = int(counts.argmax())
        out.append((cell.row, cell.col, winner, float(counts[winner] / counts.sum())))
    return out


def make_hard_survey(
    out_dir: str | Path,
    *,
    images: int,
    seed: int = 0,
    rows: int = 5,
    cols: int = 8,
    cell_px: int = CELL_PX,
    on_image: Callable[[int, int], None] | None = None,
) -> SyntheticSurvey:
    """Write ``images`` photos (image ``i`` tagged ``CLASSES[i % 4]``) and their cells."""
    validate_grid(rows, cols)
    if images < 1 or cell_px < 16:
        raise ValueError(f"need at least 1 image and 16 px cells, got {images}, {cell_px}")
    out_dir = Path(out_dir)
    root = out_dir / "images"
    root.mkdir(parents=True, exist_ok=False)
    (out_dir / "SOURCES.txt").write_text(SOURCES, encoding="utf-8")
    labels: list[CellLabel] = []
    keys: list[str] = []
    with (
        (out_dir / "cell_cases.csv").open("w", newline="", encoding="utf-8") as cells_file,
        (out_dir / "image_cases.csv").open("w", newline="", encoding="utf-8") as images_file,
    ):
        cell_rows = csv.writer(cells_file)
        cell_rows.writerow(["image", "row", "col", "label", "purity", "minority", "tag"])
        image_rows = csv.writer(images_file)
        image_rows.writerow(["image", *ImageCase.__dataclass_fields__])
        for index in range(images):
            tag = CLASSES[index % len(CLASSES)]
            image, seen, case = _render_dominated(seed, index, tag, rows, cols)
            if cell_px != CELL_PX:
                image = image.resize((cols * cell_px, rows * cell_px), Image.Resampling.LANCZOS)
            key = f"{tag}/img_{index:04d}.jpg"
            (root / tag).mkdir(exist_ok=True)
            image.save(root / key, format="JPEG", quality=case.jpeg_quality)
            keys.append(key)
            image_rows.writerow([key, *vars(case).values()])
            for row, col, winner, purity in cell_majorities(seen, rows, cols):
                name = CLASSES[winner]
                labels.append(CellLabel(key, row, col, name))
                minority = int(name != CLASSES[0] and name != tag)
                cell_rows.writerow([key, row, col, name, f"{purity:.3f}", minority, tag])
            if on_image is not None:
                on_image(index + 1, images)
    return SyntheticSurvey(
        root=root,
        cells_csv=write_cell_labels(out_dir / "cells.csv", labels),
        classes=CLASSES,
        rows=rows,
        cols=cols,
        image_keys=tuple(keys),
    )


def main(argv: list[str] | None = None) -> int:
    return survey_main(argv, __doc__.splitlines()[0], make_hard_survey, CELL_PX)


if __name__ == "__main__":
    raise SystemExit(main())
