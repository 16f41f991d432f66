"""The hard survey: layout, majority-class cells, the cases it records, its sources."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bench.hard_survey import CLASSES, WATER, cell_majorities, make_hard_survey, textures
from ml.labels import read_cell_labels


@pytest.fixture(scope="module")
def survey_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("hard") / "s"
    make_hard_survey(folder, images=4, seed=4, cell_px=32)
    return folder


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def test_layout_tags_and_sources(survey_dir: Path) -> None:
    labels = read_cell_labels(survey_dir / "cells.csv", list(CLASSES))
    assert len(labels) == 4
    sources = (survey_dir / "SOURCES.txt").read_text()
    assert "CC BY 2.0" in sources and sources.count("CC0") >= 3
    for key, cells in labels.items():
        tag = key.split("/")[0]
        assert key.endswith(".jpg") and len(cells) == 40
        with Image.open(survey_dir / "images" / key) as image:
            assert image.format == "JPEG" and image.size == (8 * 32, 5 * 32)
        counts = np.bincount(list(cells.values()), minlength=len(CLASSES))
        if tag == "Background":
            assert counts[1:].sum() == 0
        else:
            # the tag's class is the dominant seagrass class of its photo
            assert counts[CLASSES.index(tag)] == counts[1:].max() > 0


def test_cases_describe_every_cell_and_photo(survey_dir: Path) -> None:
    cells = _rows(survey_dir / "cell_cases.csv")
    assert len(cells) == 4 * 40
    purities = [float(row["purity"]) for row in cells]
    assert min(purities) >= 0.25 and max(purities) == 1.0
    assert any(p < 0.9 for p in purities), "meadow edges cross cells"
    for row in cells:
        minority = row["label"] not in ("Background", row["tag"])
        assert row["minority"] == str(int(minority))
    photos = _rows(survey_dir / "image_cases.csv")
    assert len(photos) == 4
    for photo in photos:
        assert 0.35 <= float(photo["red_cast"]) <= 0.95
        assert 45 <= int(photo["jpeg_quality"]) <= 90
        assert photo["open_water"] in ("True", "False")


def test_a_cell_takes_the_class_covering_most_of_it() -> None:
    seen = np.zeros((20, 20), np.int64)
    seen[:, :6] = 2  # 6 of 10 columns of the left cell: class 2 wins it
    seen[:, 10:13] = 3  # 3 of 10 columns of the right cell: background wins it
    seen[:4, 13:] = WATER  # open water counts as background
    (_, _, left, left_share), (_, _, right, right_share) = cell_majorities(seen, 1, 2)
    assert (left, left_share) == (2, 0.6)
    assert (right, right_share) == (0, 0.7)


def test_the_same_seed_gives_the_same_survey(tmp_path: Path) -> None:
    a = make_hard_survey(tmp_path / "a", images=1, seed=9, cell_px=16)
    b = make_hard_survey(tmp_path / "b", images=1, seed=9, cell_px=16)
    assert a.cells_csv.read_text() == b.cells_csv.read_text()


def test_textures_come_from_the_installed_packages() -> None:
    for texture in textures().values():
        assert texture.pixels.ndim == 2 and min(texture.pixels.shape) >= 100
        assert texture.pixels.min() >= 0.0 and texture.pixels.max() <= 1.0


def test_bad_requests_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        make_hard_survey(tmp_path / "x", images=0)
    with pytest.raises(ValueError):
        make_hard_survey(tmp_path / "y", images=1, cell_px=8)
    make_hard_survey(tmp_path / "z", images=1, cell_px=16)
    with pytest.raises(FileExistsError):
        make_hard_survey(tmp_path / "z", images=1)
