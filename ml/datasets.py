"""Folder dataset layout (DeepSeagrass): ``ROOT/<ClassName>/*.jpg|*.png``.

For whole images the class folder is the image-level label; for a patch test set it is
the patch label. Class 0 is always the background class: when no class list is given,
the classes are the sorted folder names with ``Background`` moved first if present.
Only images directly inside a class folder count; hidden files and folders are skipped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from ml.classes import DEFAULT_CLASSES
from ml.errors import SeagrassError
from ml.imageio import IMAGE_SUFFIXES, find_images

# DeepSeagrass names its background folder as the default class list does.
BACKGROUND = DEFAULT_CLASSES[0]


@dataclass(frozen=True, slots=True)
class ImageRecord:
    """One image file and its folder label (None when the layout is unlabelled)."""

    path: Path
    label: str | None


def _require_dir(root: Path) -> None:
    if not root.exists():
        raise SeagrassError(f"dataset folder not found: {root}")
    if not root.is_dir():
        raise SeagrassError(f"dataset path is not a folder: {root}")


def _images_in(folder: Path) -> list[Path]:
    return sorted(
        path
        for path in folder.iterdir()
        if path.is_file()
        and path.suffix.lower() in IMAGE_SUFFIXES
        and not path.name.startswith(".")
    )


def default_class_order(names: Sequence[str]) -> list[str]:
    """Sorted names, with ``Background`` first when present (class 0 is background)."""
    ordered = sorted(names)
    if BACKGROUND in ordered:
        ordered.remove(BACKGROUND)
        ordered.insert(0, BACKGROUND)
    return ordered


def scan_labelled_folder(
    root: str | Path, classes: Sequence[str] | None = None
) -> tuple[list[str], list[ImageRecord]]:
    """The classes and the labelled images of a ``ROOT/<Class>/`` folder.

    With ``classes`` given, the order follows it, a class may have no folder, and a
    folder that is not a class is an error. Records are sorted by class, then path.
    """
    root = Path(root)
    _require_dir(root)
    folders = {
        path.name: path
        for path in root.iterdir()
        if path.is_dir() and not path.name.startswith(".")
    }
    if classes is None:
        if not folders:
            raise SeagrassError(f"{root} has no class folders (expected ROOT/<Class>/*.png)")
        ordered = default_class_order(list(folders))
    else:
        ordered = list(classes)
        if len(set(ordered)) != len(ordered):
            raise SeagrassError(f"class list has duplicates: {ordered}")
        unknown = sorted(set(folders) - set(ordered))
        if unknown:
            raise SeagrassError(
                f"{root} has folder(s) {', '.join(unknown)} that are not classes "
                f"({', '.join(ordered)})"
            )
    records = [
        ImageRecord(path=path, label=name)
        for name in ordered
        if name in folders
        for path in _images_in(folders[name])
    ]
    if not records:
        raise SeagrassError(f"{root} has no images in its class folders")
    return ordered, records


def scan_images(root: str | Path) -> list[ImageRecord]:
    """Every image under ``root`` (any layout, recursively), unlabelled, sorted."""
    root = Path(root)
    _require_dir(root)
    images = find_images(root)
    if not images:
        raise SeagrassError(f"no images found in {root}")
    return [ImageRecord(path=path, label=None) for path in images]


def class_folder_names(classes: Sequence[str]) -> list[str]:
    """Folder names for class names: the names themselves when they are safe path parts
    (a training folder made from a project is laid out with these)."""
    names = []
    for index, name in enumerate(classes):
        safe = "".join(ch if ch.isalnum() or ch in "-_ " else "_" for ch in name).strip()
        names.append(safe if safe and safe not in names else f"class_{index}")
    return names
