"""Folder dataset layout: class order, unknown folders, empty and missing folders."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from ml.datasets import ImageRecord, scan_images, scan_labelled_folder
from ml.errors import SeagrassError


def _image(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (8, 8), (10, 120, 30)).save(path)
    return path


@pytest.fixture
def root(tmp_path: Path) -> Path:
    for name in ("Strappy/b.png", "Strappy/a.jpg", "Background/x.png", "Ferny/f.PNG"):
        _image(tmp_path / name)
    (tmp_path / "Ferny" / "notes.txt").write_text("not an image")
    (tmp_path / "Ferny" / ".hidden.png").write_bytes(b"")
    _image(tmp_path / "Ferny" / "nested" / "deep.png")  # not directly in the class folder
    (tmp_path / ".cache").mkdir()
    (tmp_path / "cells.csv").write_text("image,row,col,label\n")
    return tmp_path


def test_default_order_puts_background_first(root: Path) -> None:
    classes, records = scan_labelled_folder(root)
    assert classes == ["Background", "Ferny", "Strappy"]
    assert records == [
        ImageRecord(root / "Background/x.png", "Background"),
        ImageRecord(root / "Ferny/f.PNG", "Ferny"),
        ImageRecord(root / "Strappy/a.jpg", "Strappy"),
        ImageRecord(root / "Strappy/b.png", "Strappy"),
    ]


def test_given_classes_set_order_and_may_lack_folders(root: Path) -> None:
    order = ["Background", "Strappy", "Rounded", "Ferny"]
    classes, records = scan_labelled_folder(root, order)
    assert classes == order
    assert [r.label for r in records] == ["Background", "Strappy", "Strappy", "Ferny"]


def test_unknown_folder_is_one_line_error(root: Path) -> None:
    with pytest.raises(SeagrassError, match=r"folder\(s\) Strappy that are not classes") as info:
        scan_labelled_folder(root, ["Background", "Ferny"])
    assert "\n" not in str(info.value)
    with pytest.raises(SeagrassError, match="duplicates"):
        scan_labelled_folder(root, ["Background", "Ferny", "Ferny", "Strappy"])


def test_missing_empty_and_file_roots(tmp_path: Path) -> None:
    with pytest.raises(SeagrassError, match="not found"):
        scan_labelled_folder(tmp_path / "nope")
    with pytest.raises(SeagrassError, match="no class folders"):
        scan_labelled_folder(tmp_path)
    (tmp_path / "Ferny").mkdir()
    with pytest.raises(SeagrassError, match="no images in its class folders"):
        scan_labelled_folder(tmp_path)
    with pytest.raises(SeagrassError, match="no images found"):
        scan_images(tmp_path)
    file = _image(tmp_path / "one.png")
    with pytest.raises(SeagrassError, match="not a folder"):
        scan_labelled_folder(file)


def test_scan_images_any_layout(root: Path) -> None:
    records = scan_images(root)
    assert all(r.label is None for r in records)
    assert {r.path.relative_to(root).as_posix() for r in records} == {
        "Background/x.png",
        "Ferny/f.PNG",
        "Ferny/nested/deep.png",
        "Strappy/a.jpg",
        "Strappy/b.png",
    }
