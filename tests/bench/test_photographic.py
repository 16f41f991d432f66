"""The photographic composites: layout, true cells, and the same scene at any size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bench.photographic import CLASSES, make_photographic_survey, textures
from ml.labels import read_cell_labels


def test_survey_layout_labels_and_sources(tmp_path: Path) -> None:
    survey = make_photographic_survey(tmp_path / "s", images=8, seed=3, cell_px=24)
    assert survey.classes == CLASSES and (survey.rows, survey.cols) == (5, 8)
    assert (tmp_path / "s" / "SOURCES.txt").read_text().count("CC0") >= 3
    labels = read_cell_labels(survey.cells_csv, list(CLASSES))
    assert sorted(labels) == sorted(survey.image_keys)
    for key in survey.image_keys:
        folder = key.split("/")[0]
        with Image.open(survey.root / key) as image:
            assert image.size == (8 * 24, 5 * 24) and image.mode == "RGB"
        cells = labels[key]
        assert len(cells) == 40
        found = {CLASSES[label] for label in cells.values()}
        if folder == "Background":
            assert found == {"Background"}
        else:
            # seagrass images hold their class (30-80 % of cells) and background
            share = sum(CLASSES[v] == folder for v in cells.values()) / 40
            assert found <= {"Background", folder} and 0.25 <= share <= 0.85


def test_the_same_seed_gives_the_same_scene_at_twice_the_resolution(tmp_path: Path) -> None:
    small = make_photographic_survey(tmp_path / "a", images=4, seed=5, cell_px=24)
    large = make_photographic_survey(tmp_path / "b", images=4, seed=5, cell_px=48)
    assert small.cells_csv.read_text() == large.cells_csv.read_text()
    key = small.image_keys[3]
    with Image.open(small.root / key) as a, Image.open(large.root / key) as b:
        down = np.asarray(b.convert("RGB").resize(a.size, Image.Resampling.BOX), float)
        assert np.abs(down - np.asarray(a.convert("RGB"), float)).mean() < 20


def test_textures_come_from_the_installed_package() -> None:
    found = textures()
    assert {"Strappy", "Ferny", "Rounded"} <= set(found)
    for texture in found.values():
        assert texture.pixels.ndim == 2 and min(texture.pixels.shape) >= 192
        assert texture.pixels.min() >= 0.0 and texture.pixels.max() <= 1.0


def test_bad_requests_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        make_photographic_survey(tmp_path / "x", images=0)
    with pytest.raises(ValueError):
        make_photographic_survey(tmp_path / "y", images=2, classes=("Ferny", "Background"))
    make_photographic_survey(tmp_path / "z", images=1, cell_px=16)
    with pytest.raises(FileExistsError):
        make_photographic_survey(tmp_path / "z", images=1, cell_px=16)
