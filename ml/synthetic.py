"""Synthetic seagrass surveys for tests and demos.

Each image is a textured seabed (sand to blue-green water, grain noise, light
caustics) on a rows x cols grid; every cell is either background or the image's one
morphotype, drawn as a procedural texture clipped to the cell:

* Ferny: thin stems carrying many small paired leaflets (feathery),
* Rounded: clusters of small round or oval leaves on short stalks,
* Strappy: long thin strap-like blades.

Plant and seabed colours and brightness vary per image and are drawn from the same
distribution for every morphotype, so a model must learn texture, not mean colour.
Images go to ``ROOT/<Class>/img_NNNN.png`` (the folder is the image-level label;
images with no seagrass go to ``ROOT/Background``) and the true cell labels to a
cells CSV (see ml.labels). Output is deterministic for a seed: image ``i`` depends
only on ``(seed, i)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from ml.classes import DEFAULT_CLASSES
from ml.errors import SeagrassError
from ml.grid import grid_cells, validate_grid
from ml.labels import CellLabel, write_cell_labels

BACKGROUND = DEFAULT_CLASSES[0]

Rng = np.random.Generator
# Draws one cell's plant shapes: (alpha draw, shade draw, width, height, rng, scale).
TextureFn = Callable[[ImageDraw.ImageDraw, ImageDraw.ImageDraw, int, int, Rng, float], None]


@dataclass(frozen=True)
class SyntheticSurvey:
    """Where a synthetic survey was written and what it holds."""

    root: Path
    cells_csv: Path
    classes: tuple[str, ...]
    rows: int
    cols: int
    image_keys: tuple[str, ...]


@dataclass(frozen=True)
class SyntheticPatchSet:
    """Where a synthetic patch test set was written (``root/<Class>/*.png``)."""

    root: Path
    classes: tuple[str, ...]
    counts: dict[str, int]


# ---------------------------------------------------------------- seabed


def _smooth_noise(rng: Rng, width: int, height: int, cells: int) -> np.ndarray:
    """Low-frequency noise in [0, 1]: a small random grid upsampled bicubically."""
    gw, gh = max(2, width // cells), max(2, height // cells)
    coarse = rng.random((gh, gw), dtype=np.float32)
    image = Image.fromarray((coarse * 255).astype(np.uint8)).resize(
        (width, height), Image.Resampling.BICUBIC
    )
    return np.asarray(image, dtype=np.float32) / 255.0


def _caustics(rng: Rng, width: int, height: int) -> np.ndarray:
    """Bright wavy light network in [0, 1] from two interfering warped sine fields."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    f1, f2 = rng.uniform(0.03, 0.07, 2)
    p1, p2, p3, p4 = rng.uniform(0, 2 * math.pi, 4)
    a = np.sin(x * f1 + 2.5 * np.sin(y * f2 * 0.7 + p1) + p2)
    b = np.sin(y * f2 + 2.5 * np.sin(x * f1 * 0.8 + p3) + p4)
    field = np.abs(a + b) / 2.0
    return np.clip((field - 0.75) / 0.25, 0.0, 1.0) ** 2


def _seabed(rng: Rng, width: int, height: int) -> np.ndarray:
    """Float RGB (h, w, 3) in 0..255: sand mixed with blue-green water, grain, mottling."""
    sand = np.array([196, 180, 132], np.float32)
    water = np.array([70, 130, 140], np.float32)
    mix = rng.uniform(0.0, 1.0)
    base = sand * (1 - mix) + water * mix
    # Water absorbs red first: a per-image cast, mostly on the red channel.
    cast = np.array([rng.uniform(0.7, 1.05), rng.uniform(0.9, 1.1), rng.uniform(0.9, 1.1)])
    base = base * cast.astype(np.float32)
    mottle = _smooth_noise(rng, width, height, int(rng.integers(24, 64)))
    ripples = _smooth_noise(rng, width, height, 8)
    shade = 0.8 + 0.3 * mottle + 0.1 * ripples
    grain = rng.standard_normal((height, width, 1), dtype=np.float32)
    return base[None, None, :] * shade[..., None] + grain * rng.uniform(4, 10)


# ---------------------------------------------------------------- textures


def _ferny(
    alpha: ImageDraw.ImageDraw, shade: ImageDraw.ImageDraw, w: int, h: int, rng: Rng, s: float
) -> None:
    stems = int(rng.integers(3, 6) * max(1.0, w * h / (3072 * s * s)))
    for _ in range(stems):
        x, y = rng.uniform(-0.1 * w, 1.1 * w), rng.uniform(0.2 * h, 1.2 * h)
        angle = rng.uniform(-math.pi * 0.85, -math.pi * 0.15)
        length = rng.uniform(0.5, 1.0) * max(w, h) * s
        steps = int(length / (3.0 * s)) + 1
        step = length / steps
        tone = int(rng.integers(150, 256))
        for i in range(steps):
            angle += rng.normal(0.0, 0.06)
            nx, ny = x + step * math.cos(angle), y + step * math.sin(angle)
            alpha.line([(x, y), (nx, ny)], fill=255, width=1)
            shade.line([(x, y), (nx, ny)], fill=tone, width=1)
            # A pair of short leaflets at each node, shorter towards the tip.
            leaf = (3.5 + 2.5 * (1 - i / steps)) * s
            for side in (-1, 1):
                la = angle + side * rng.uniform(0.9, 1.3)
                tip = (nx + leaf * math.cos(la), ny + leaf * math.sin(la))
                alpha.line([(nx, ny), tip], fill=255, width=max(1, round(1.4 * s)))
                shade.line([(nx, ny), tip], fill=min(255, tone + 25), width=max(1, round(1.4 * s)))
            x, y = nx, ny


def _rounded(
    alpha: ImageDraw.ImageDraw, shade: ImageDraw.ImageDraw, w: int, h: int, rng: Rng, s: float
) -> None:
    clusters = int(rng.integers(4, 8) * max(1.0, w * h / (3072 * s * s)))
    for _ in range(clusters):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        for _ in range(int(rng.integers(3, 7))):
            angle = rng.uniform(0, 2 * math.pi)
            dist = rng.uniform(2, 9) * s
            lx, ly = cx + dist * math.cos(angle), cy + dist * math.sin(angle)
            rx, ry = rng.uniform(2.5, 4.5) * s, rng.uniform(2.0, 3.5) * s
            tone = int(rng.integers(140, 256))
            alpha.line([(cx, cy), (lx, ly)], fill=255, width=1)
            shade.line([(cx, cy), (lx, ly)], fill=tone, width=1)
            box = [(lx - rx, ly - ry), (lx + rx, ly + ry)]
            alpha.ellipse(box, fill=255)
            shade.ellipse(box, fill=tone)
            # Darker rim so leaves read as separate discs rather than one blob.
            shade.ellipse(box, outline=max(0, tone - 70), width=1)


def _strappy(
    alpha: ImageDraw.ImageDraw, shade: ImageDraw.ImageDraw, w: int, h: int, rng: Rng, s: float
) -> None:
    blades = int(rng.integers(10, 18) * max(1.0, w * h / (3072 * s * s)))
    lean = rng.uniform(-0.5, 0.5)
    for _ in range(blades):
        x, y = rng.uniform(-0.2 * w, 1.2 * w), rng.uniform(0.6 * h, 1.4 * h)
        angle = -math.pi / 2 + lean + rng.normal(0.0, 0.25)
        length = rng.uniform(1.0, 2.0) * h * s
        width = max(2, round(rng.uniform(2.5, 4.5) * s))
        bend = rng.normal(0.0, 0.006)
        tone = int(rng.integers(130, 256))
        points = [(x, y)]
        for _ in range(6):
            angle += bend * length / 6
            x, y = x + length / 6 * math.cos(angle), y + length / 6 * math.sin(angle)
            points.append((x, y))
        alpha.line(points, fill=255, width=width, joint="curve")
        shade.line(points, fill=tone, width=width, joint="curve")
        # Midrib highlight: a blade has a lighter centre line, unlike a stem.
        shade.line(points, fill=min(255, tone + 40), width=max(1, width // 3))


TEXTURES: dict[str, TextureFn] = {"Ferny": _ferny, "Rounded": _rounded, "Strappy": _strappy}


def _texture_for(name: str, index: int) -> TextureFn:
    """Named textures for the default morphotypes; other class names cycle through them."""
    if name in TEXTURES:
        return TEXTURES[name]
    return list(TEXTURES.values())[index % len(TEXTURES)]


def _plant_colour(rng: Rng) -> np.ndarray:
    """Olive to deep green, brightness varied; shared by all morphotypes."""
    green = np.array([rng.uniform(40, 110), rng.uniform(90, 170), rng.uniform(30, 90)], np.float32)
    return green * rng.uniform(0.5, 1.1)


def _draw_cell(
    alpha: Image.Image,
    shade: Image.Image,
    box: tuple[int, int, int, int],
    texture: TextureFn,
    rng: Rng,
    scale: float,
) -> None:
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    cell_alpha = Image.new("L", (w, h), 0)
    cell_shade = Image.new("L", (w, h), 0)
    texture(ImageDraw.Draw(cell_alpha), ImageDraw.Draw(cell_shade), w, h, rng, scale)
    # Clipped to the cell, so a background cell never holds seagrass pixels.
    alpha.paste(cell_alpha, (x0, y0))
    shade.paste(cell_shade, (x0, y0))


def _render(
    rng: Rng,
    width: int,
    height: int,
    boxes: Sequence[tuple[int, int, int, int]],
    texture: TextureFn | None,
    scale: float,
) -> Image.Image:
    """Seabed with ``texture`` drawn in each box, then lighting and noise over all."""
    image = _seabed(rng, width, height)
    if texture is not None and boxes:
        alpha = Image.new("L", (width, height), 0)
        shade = Image.new("L", (width, height), 0)
        for box in boxes:
            _draw_cell(alpha, shade, box, texture, rng, scale)
        a = np.asarray(alpha, np.float32)[..., None] / 255.0
        tone = np.asarray(shade, np.float32)[..., None] / 255.0
        plant = _plant_colour(rng)[None, None, :] * (0.55 + 0.6 * tone)
        image = image * (1 - a) + plant * a
    light = _caustics(rng, width, height)[..., None]
    image = image * rng.uniform(0.7, 1.2) + light * rng.uniform(30, 80)
    image = image + rng.standard_normal(image.shape, dtype=np.float32) * rng.uniform(2, 6)
    return Image.fromarray(np.clip(image, 0, 255).astype(np.uint8), "RGB")


# ---------------------------------------------------------------- surveys


def _check_classes(classes: Sequence[str]) -> tuple[str, ...]:
    classes = tuple(classes)
    if len(classes) < 2 or len(set(classes)) != len(classes):
        raise SeagrassError(f"need at least 2 distinct classes, got {list(classes)}")
    if classes[0] != BACKGROUND:
        raise SeagrassError(f"class 0 must be {BACKGROUND!r}, got {classes[0]!r}")
    for name in classes:
        if not name or "/" in name or "\\" in name or name.startswith("."):
            raise SeagrassError(f"class name {name!r} cannot be used as a folder name")
    return classes


def _prepare_dir(path: Path) -> None:
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise SeagrassError(f"{path} already exists and is not an empty folder")
    path.mkdir(parents=True, exist_ok=True)


def _seagrass_cells(rng: Rng, rows: int, cols: int, share: float) -> np.ndarray:
    """Boolean (rows, cols) mask of seagrass cells: a spatially coherent patch of meadow."""
    count = min(rows * cols, max(1, round(share * rows * cols)))
    field = _smooth_noise(rng, cols * 4, rows * 4, 6)[::4, ::4][:rows, :cols]
    field = field + rng.normal(0.0, 0.15, field.shape)
    order = np.argsort(-field, axis=None, kind="stable")[:count]
    mask = np.zeros(rows * cols, dtype=bool)
    mask[order] = True
    return mask.reshape(rows, cols)


def make_survey(
    out_dir: str | Path,
    *,
    images: int,
    seed: int = 0,
    classes: Sequence[str] = DEFAULT_CLASSES,
    rows: int = 5,
    cols: int = 8,
    cell_size: tuple[int, int] = (64, 48),
    seagrass_share: tuple[float, float] = (0.3, 0.8),
) -> SyntheticSurvey:
    """Write ``images`` survey images and their true cell labels under ``out_dir``.

    Layout: ``out_dir/images/<Class>/img_NNNN.png`` and ``out_dir/cells.csv``. Image
    ``i`` shows class ``classes[i % len(classes)]`` (so every class appears once
    ``images >= len(classes)``); in a seagrass image a share drawn from
    ``seagrass_share`` of the cells is that morphotype and the rest background.
    ``cell_size`` is (width, height) in pixels.
    """
    classes = _check_classes(classes)
    validate_grid(rows, cols)
    cell_w, cell_h = cell_size
    if images < 1:
        raise SeagrassError(f"need at least 1 image, got {images}")
    if cell_w < 8 or cell_h < 8:
        raise SeagrassError(f"cells must be at least 8x8 px, got {cell_w}x{cell_h}")
    low, high = seagrass_share
    if not 0.0 < low <= high <= 1.0:
        raise SeagrassError(
            f"seagrass share must satisfy 0 < low <= high <= 1, got {seagrass_share}"
        )
    out_dir = Path(out_dir)
    root = out_dir / "images"
    _prepare_dir(root)
    width, height = cols * cell_w, rows * cell_h
    cells = grid_cells(width, height, rows, cols)
    scale = min(cell_w / 64, cell_h / 48)
    labels: list[CellLabel] = []
    keys: list[str] = []
    for index in range(images):
        rng = np.random.default_rng([seed, index])
        class_index = index % len(classes)
        name = classes[class_index]
        if class_index == 0:
            mask = np.zeros((rows, cols), dtype=bool)
            texture = None
        else:
            mask = _seagrass_cells(rng, rows, cols, float(rng.uniform(low, high)))
            texture = _texture_for(name, class_index - 1)
        boxes = [cell.box() for cell in cells if mask[cell.row, cell.col]]
        image = _render(rng, width, height, boxes, texture, scale)
        key = f"{name}/img_{index:04d}.png"
        (root / name).mkdir(exist_ok=True)
        image.save(root / key, format="PNG", compress_level=1)
        keys.append(key)
        labels.extend(
            CellLabel(key, cell.row, cell.col, name if mask[cell.row, cell.col] else BACKGROUND)
            for cell in cells
        )
    cells_csv = write_cell_labels(out_dir / "cells.csv", labels)
    return SyntheticSurvey(
        root=root,
        cells_csv=cells_csv,
        classes=classes,
        rows=rows,
        cols=cols,
        image_keys=tuple(keys),
    )


def make_patch_set(
    out_dir: str | Path,
    *,
    patches_per_class: int,
    seed: int = 0,
    classes: Sequence[str] = DEFAULT_CLASSES,
    size: int | tuple[int, int] = (64, 48),
) -> SyntheticPatchSet:
    """Write a DeepSeagrass-style patch test set: ``out_dir/<Class>/patch_NNNN.png``.

    Each file is one patch of ``size`` (width, height) px, all background or all one
    morphotype, drawn with the same generators as ``make_survey``.
    """
    classes = _check_classes(classes)
    w, h = (size, size) if isinstance(size, int) else size
    if w < 8 or h < 8:
        raise SeagrassError(f"patches must be at least 8x8 px, got {w}x{h}")
    if patches_per_class < 1:
        raise SeagrassError(f"need at least 1 patch per class, got {patches_per_class}")
    root = Path(out_dir)
    _prepare_dir(root)
    scale = min(w / 64, h / 48)
    counts: dict[str, int] = {}
    for class_index, name in enumerate(classes):
        (root / name).mkdir()
        texture = None if class_index == 0 else _texture_for(name, class_index - 1)
        for i in range(patches_per_class):
            # A distinct stream from make_survey's (which uses two-element seeds).
            rng = np.random.default_rng([seed, 1_000_003, class_index, i])
            image = _render(rng, w, h, [(0, 0, w, h)] if texture else [], texture, scale)
            image.save(root / name / f"patch_{i:04d}.png", format="PNG", compress_level=1)
        counts[name] = patches_per_class
    return SyntheticPatchSet(root=root, classes=classes, counts=counts)
