"""Synthetic surveys: determinism, folder layout and agreement with the cells CSV."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ml.classes import DEFAULT_CLASSES
from ml.cli import main
from ml.datasets import scan_labelled_folder
from ml.errors import SeagrassError
from ml.labels import read_cell_labels
from ml.synthetic import make_patch_set, make_survey


def _digests(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    a = make_survey(tmp_path / "a", images=4, seed=3, rows=2, cols=3)
    b = make_survey(tmp_path / "b", images=4, seed=3, rows=2, cols=3)
    c = make_survey(tmp_path / "c", images=4, seed=4, rows=2, cols=3)
    assert _digests(tmp_path / "a") == _digests(tmp_path / "b")
    assert _digests(tmp_path / "a") != _digests(tmp_path / "c")
    assert a.image_keys == b.image_keys
    # Image i depends only on (seed, i): a longer survey starts with the same images.
    d = make_survey(tmp_path / "d", images=6, seed=3, rows=2, cols=3)
    assert (d.root / d.image_keys[3]).read_bytes() == (a.root / a.image_keys[3]).read_bytes()
    del c


def test_layout_and_cells_csv_agree(tmp_path: Path) -> None:
    survey = make_survey(tmp_path, images=8, seed=0, rows=5, cols=8, cell_size=(32, 24))
    assert survey.root == tmp_path / "images" and survey.cells_csv == tmp_path / "cells.csv"
    classes, records = scan_labelled_folder(survey.root, DEFAULT_CLASSES)
    assert classes == list(DEFAULT_CLASSES)
    assert sorted(r.path.relative_to(survey.root).as_posix() for r in records) == sorted(
        survey.image_keys
    )
    labels = read_cell_labels(survey.cells_csv, DEFAULT_CLASSES)
    assert set(labels) == set(survey.image_keys)
    for record in records:
        key = record.path.relative_to(survey.root).as_posix()
        cells = labels[key]
        assert set(cells) == {(r, c) for r in range(5) for c in range(8)}
        with Image.open(record.path) as image:
            assert image.size == (8 * 32, 5 * 24) and image.mode == "RGB"
        assert record.label is not None
        present = set(cells.values())
        if record.label == "Background":
            assert present == {0}
        else:
            # Only the image's own morphotype and background, and the morphotype somewhere.
            assert present <= {0, DEFAULT_CLASSES.index(record.label)}
            assert DEFAULT_CLASSES.index(record.label) in present
    assert {r.label for r in records} == set(DEFAULT_CLASSES)


def test_background_cells_hold_no_plants(tmp_path: Path) -> None:
    """A seagrass cell differs from the seabed; a background cell's pixels do not jump."""
    survey = make_survey(tmp_path, images=2, seed=1, rows=2, cols=2, seagrass_share=(0.5, 0.5))
    labels = read_cell_labels(survey.cells_csv, DEFAULT_CLASSES)
    key = survey.image_keys[1]
    pixels = np.asarray(Image.open(survey.root / key), np.float32)
    h, w = pixels.shape[0] // 2, pixels.shape[1] // 2
    spread = {
        cell: float(pixels[cell[0] * h : (cell[0] + 1) * h, cell[1] * w : (cell[1] + 1) * w].std())
        for cell in labels[key]
    }
    grass = [s for cell, s in spread.items() if labels[key][cell] != 0]
    sand = [s for cell, s in spread.items() if labels[key][cell] == 0]
    assert len(grass) == 2 and len(sand) == 2
    assert min(grass) > max(sand)


def test_patch_set_layout(tmp_path: Path) -> None:
    patch_set = make_patch_set(tmp_path / "p", patches_per_class=3, seed=2, size=40)
    classes, records = scan_labelled_folder(patch_set.root)
    assert classes == list(DEFAULT_CLASSES)
    assert len(records) == 12 and patch_set.counts == dict.fromkeys(DEFAULT_CLASSES, 3)
    for record in records:
        with Image.open(record.path) as image:
            assert image.size == (40, 40)
    again = make_patch_set(tmp_path / "q", patches_per_class=3, seed=2, size=40)
    assert _digests(patch_set.root) == _digests(again.root)


def test_custom_classes(tmp_path: Path) -> None:
    classes = ("Background", "Seagrass")
    survey = make_survey(tmp_path, images=3, classes=classes, rows=2, cols=2)
    assert sorted(p.name for p in survey.root.iterdir()) == ["Background", "Seagrass"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"images": 0}, "at least 1 image"),
        ({"images": 1, "classes": ("Ferny", "Background")}, "class 0 must be 'Background'"),
        ({"images": 1, "classes": ("Background",)}, "at least 2 distinct"),
        ({"images": 1, "classes": ("Background", "a/b")}, "folder name"),
        ({"images": 1, "rows": 0}, "at least 1 row"),
        ({"images": 1, "cell_size": (4, 48)}, "at least 8x8"),
        ({"images": 1, "seagrass_share": (0.9, 0.2)}, "seagrass share"),
    ],
)
def test_bad_arguments(tmp_path: Path, kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(SeagrassError, match=message):
        make_survey(tmp_path, **kwargs)  # type: ignore[arg-type]


def test_refuses_non_empty_output(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "mine.txt").write_text("keep me")
    with pytest.raises(SeagrassError, match="not an empty folder"):
        make_survey(tmp_path, images=1)
    assert (tmp_path / "images" / "mine.txt").read_text() == "keep me"


def test_cli_writes_survey_and_patches(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "syn"
    argv = ["make-synthetic", "--out", str(out), "--images", "4", "--seed", "1"]
    argv += ["--rows", "2", "--cols", "3", "--cell-width", "32", "--cell-height", "32"]
    assert main([*argv, "--patches", "2"]) == 0
    printed = capsys.readouterr().out
    assert str(out / "images") in printed and str(out / "cells.csv") in printed
    assert str(out / "patches") in printed
    assert len(read_cell_labels(out / "cells.csv", DEFAULT_CLASSES)) == 4
    assert len(list((out / "patches").rglob("*.png"))) == 8
    assert main(argv) == 1  # output already there: one-line error, not a traceback
    assert "not an empty folder" in capsys.readouterr().err
