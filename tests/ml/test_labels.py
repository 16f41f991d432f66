"""Cells CSV: round trip, key matching and every validation error."""

from __future__ import annotations

from pathlib import Path

import pytest

from ml.errors import SeagrassError
from ml.labels import (
    CellLabel,
    image_key,
    match_images,
    read_cell_label_rows,
    read_cell_labels,
    write_cell_labels,
)

CLASSES = ("Background", "Ferny", "Rounded", "Strappy")


def test_round_trip_keeps_extra_columns(tmp_path: Path) -> None:
    rows = [
        CellLabel("Ferny/img_0001.png", 0, 0, "Ferny", {"prob_Ferny": 0.9}),
        CellLabel("Ferny/img_0001.png", 0, 1, "Background", {"prob_Ferny": 0.2}),
        CellLabel('odd, name "q".png', 4, 7, "Strappy"),
    ]
    path = write_cell_labels(tmp_path / "sub" / "cells.csv", rows)
    assert path.read_text().splitlines()[0] == "image,row,col,label,prob_Ferny"
    back = read_cell_label_rows(path, CLASSES)
    assert back == rows  # extra is not compared
    assert back[0].extra == {"prob_Ferny": "0.9"}
    assert back[2].extra == {"prob_Ferny": ""}
    labels = read_cell_labels(path, CLASSES)
    assert labels == {
        "Ferny/img_0001.png": {(0, 0): 1, (0, 1): 0},
        'odd, name "q".png': {(4, 7): 3},
    }
    assert not list(tmp_path.glob("sub/.*tmp"))  # no temporary file left behind


def test_reads_bom_spaces_and_reordered_columns(tmp_path: Path) -> None:
    path = tmp_path / "cells.csv"
    path.write_text("\ufefflabel, col ,row,image\r\n Ferny ,2,1,a.png\r\n", encoding="utf-8")
    assert read_cell_labels(path, CLASSES) == {"a.png": {(1, 2): 1}}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty file"),
        ("image,row,label\na.png,0,Ferny\n", r":1: missing column\(s\) col"),
        (
            "image,row,col,label\na.png,0,0,Ferny\na.png,1,0,Seaweed\n",
            r":3: unknown label 'Seaweed'",
        ),
        ("image,row,col,label\na.png,x,0,Ferny\n", r":2: row must be a whole number"),
        ("image,row,col,label\na.png,0,1.5,Ferny\n", r":2: col must be a whole number"),
        ("image,row,col,label\na.png,-1,0,Ferny\n", r":2: row must be 0 or more"),
        ("image,row,col,label\n,0,0,Ferny\n", r":2: empty image name"),
        ("image,row,col,label\na.png,0,0\n", r":2: expected 4 fields"),
        ("image,row,col,label\na.png,0,0,Ferny,extra\n", r":2: expected 4 fields"),
        (
            "image,row,col,label\na.png,0,0,Ferny\nb.png,0,0,Ferny\na.png,0,0,Rounded\n",
            r":4: cell row 0 col 0 of a.png already labelled on line 2",
        ),
    ],
)
def test_validation_errors_name_the_line(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "cells.csv"
    path.write_text(text)
    with pytest.raises(SeagrassError, match=message) as info:
        read_cell_labels(path, CLASSES)
    assert "\n" not in str(info.value)


def test_missing_directory_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(SeagrassError, match="labels file not found"):
        read_cell_labels(tmp_path / "nope.csv", CLASSES)
    with pytest.raises(SeagrassError, match="is a directory"):
        read_cell_labels(tmp_path, CLASSES)
    binary = tmp_path / "b.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(SeagrassError, match="not a UTF-8"):
        read_cell_labels(binary, CLASSES)


def test_write_rejects_negative_cells_and_keeps_old_file(tmp_path: Path) -> None:
    path = tmp_path / "cells.csv"
    write_cell_labels(path, [CellLabel("a.png", 0, 0, "Ferny")])
    before = path.read_text()
    with pytest.raises(SeagrassError, match="negative"):
        write_cell_labels(path, [CellLabel("a.png", -1, 0, "Ferny")])
    assert path.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cells.csv"]


def test_image_key_and_matching(tmp_path: Path) -> None:
    root = tmp_path / "data"
    images = [root / "Ferny" / "a.png", root / "Strappy" / "a.png", root / "Ferny" / "b.png"]
    assert image_key(images[0], root) == "Ferny/a.png"
    assert image_key(tmp_path / "elsewhere.png", root) == "elsewhere.png"
    matched, missing = match_images(
        ["Ferny/a.png", "b.png", "a.png", "Old/b.png", "c.png"], images, root
    )
    # Relative path first; file name only when it is unique ("a.png" is not).
    assert matched == {"Ferny/a.png": images[0], "b.png": images[2], "Old/b.png": images[2]}
    assert missing == ["a.png", "c.png"]
