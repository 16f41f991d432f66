from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ml.grid import grid_cells
from ml.image_prediction import ImagePrediction
from ml.imageio import load_image
from ml.overlay import (
    BACKGROUND_COLOUR,
    OKABE_ITO,
    default_palette,
    render_overlay,
    short_names,
)

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]


def _prediction(
    width: int, height: int, labels: list[int], rows: int = 2, cols: int = 2
) -> ImagePrediction:
    probs = np.full((rows * cols, 4), 0.1)
    for index, label in enumerate(labels):
        probs[index, label] = 0.7
    return ImagePrediction(
        image="grey.png",
        width=width,
        height=height,
        rows=rows,
        cols=cols,
        classes=CLASSES,
        cells=grid_cells(width, height, rows, cols),
        probs=probs,
    )


def test_cells_are_tinted_by_class_and_a_legend_is_added() -> None:
    grey = Image.new("RGB", (800, 400), (120, 120, 120))
    prediction = _prediction(800, 400, [0, 1, 2, 3])
    overlay = render_overlay(grey, prediction, opacity=0.5)
    assert overlay.mode == "RGB"
    assert overlay.width == 800 and overlay.height > 400  # legend strip below
    pixels = np.asarray(overlay).astype(int)
    # sample near each cell's corner, away from the centred text
    background, ferny = pixels[20, 20], pixels[20, 420]
    rounded = pixels[220, 20]
    assert np.abs(background - 120).max() < 20  # background: faint grey tint only
    orange, sky_blue = np.array(OKABE_ITO[0]), np.array(OKABE_ITO[1])
    assert np.abs(ferny - (120 + 0.5 * (orange - 120))).max() < 3
    assert np.abs(rounded - (120 + 0.5 * (sky_blue - 120))).max() < 3
    # the label text (white with black outline) is drawn in the middle of a cell
    centre = pixels[80:120, 180:220]
    assert centre.max() > 240 and centre.min() < 30


def test_overlay_of_a_reduced_decode_and_of_a_small_image(sample_photo: Path) -> None:
    loaded = load_image(sample_photo, reduce_to=(200, 100))
    assert loaded.image.width < 904
    prediction = _prediction(904, 470, [1] * 40, rows=5, cols=8)
    overlay = render_overlay(loaded.image, prediction)
    assert overlay.width >= 640  # small images are upscaled so text stays legible
    assert overlay.height > overlay.width * 470 / 904


def test_palette_is_colour_blind_safe_with_grey_background() -> None:
    palette = default_palette(CLASSES)
    assert palette[0] == BACKGROUND_COLOUR
    assert palette[1:] == list(OKABE_ITO[:3])
    assert len(set(default_palette([f"C{k}" for k in range(7)]))) == 7


def test_short_names_are_unique_prefixes() -> None:
    assert short_names(CLASSES) == ["B", "F", "R", "S"]
    assert short_names(["Background", "Ferny", "Fish"]) == ["B", "Fe", "Fi"]


def test_bad_arguments() -> None:
    grey = Image.new("RGB", (100, 100))
    prediction = _prediction(100, 100, [0, 1, 2, 3])
    with pytest.raises(ValueError, match="palette"):
        render_overlay(grey, prediction, palette=[(0, 0, 0)])
    with pytest.raises(ValueError, match="opacity"):
        render_overlay(grey, prediction, opacity=2.0)
