"""Per-cell labels as CSV: ``image,row,col,label`` plus optional extra columns.

The ``image`` column holds the image's *key*: its path relative to the data root,
posix-style (``Ferny/img_0003.png``), so one CSV works on any machine and OS.

Matching a CSV to the images on disk (``match_images``): a key matches the image whose
own key (relative path) is equal; failing that, it matches by file name, but only when
exactly one image on disk has that name. So a CSV written with bare file names still
works on a flat folder, and never silently picks one of two same-named files.

Extra columns (e.g. ``prob_Ferny`` written by pseudo-labelling) are kept on write and
ignored on read.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ml.atomic import atomic_output
from ml.errors import SeagrassError

REQUIRED_COLUMNS: tuple[str, ...] = ("image", "row", "col", "label")

CellLabels = dict[str, dict[tuple[int, int], int]]


@dataclass(frozen=True)
class CellLabel:
    """The label of one grid cell of one image; ``extra`` holds optional columns."""

    image: str
    row: int
    col: int
    label: str
    extra: Mapping[str, str | float | int] = field(default_factory=dict, compare=False)


def image_key(path: str | Path, root: str | Path) -> str:
    """The CSV key of ``path``: relative to ``root``, posix-style; the file name if outside."""
    path, root = Path(path), Path(root)
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return path.name


def _parse_index(value: str, column: str, where: str) -> int:
    try:
        number = int(value.strip())
    except ValueError:
        raise SeagrassError(f"{where}: {column} must be a whole number, got {value!r}") from None
    if number < 0:
        raise SeagrassError(f"{where}: {column} must be 0 or more, got {number}")
    return number


def read_cell_label_rows(path: str | Path, classes: Sequence[str] | None = None) -> list[CellLabel]:
    """Every row of a cells CSV, validated; ``classes`` (if given) restricts the labels.

    Raises SeagrassError naming the file and line for a missing file, missing columns,
    a bad row or column number, an unknown label or a cell given twice.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SeagrassError(f"labels file not found: {path}") from None
    except IsADirectoryError:
        raise SeagrassError(f"labels file is a directory: {path}") from None
    except UnicodeDecodeError:
        raise SeagrassError(f"{path}: not a UTF-8 text CSV file") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    header = [name.strip() for name in reader.fieldnames or []]
    if not header:
        raise SeagrassError(f"{path}: empty file; expected a header {','.join(REQUIRED_COLUMNS)}")
    missing = [name for name in REQUIRED_COLUMNS if name not in header]
    if missing:
        raise SeagrassError(
            f"{path}:1: missing column(s) {', '.join(missing)}; "
            f"expected a header with {','.join(REQUIRED_COLUMNS)}"
        )
    reader.fieldnames = header
    known = set(classes) if classes is not None else None
    seen: dict[tuple[str, int, int], int] = {}
    rows: list[CellLabel] = []
    for record in reader:
        where = f"{path}:{reader.line_num}"
        if None in record or any(record.get(name) is None for name in REQUIRED_COLUMNS):
            raise SeagrassError(f"{where}: expected {len(header)} fields")
        image = record["image"].strip()
        if not image:
            raise SeagrassError(f"{where}: empty image name")
        row = _parse_index(record["row"], "row", where)
        col = _parse_index(record["col"], "col", where)
        label = record["label"].strip()
        if known is not None and label not in known:
            raise SeagrassError(
                f"{where}: unknown label {label!r}; expected one of {', '.join(classes or [])}"
            )
        cell = (image, row, col)
        if cell in seen:
            raise SeagrassError(
                f"{where}: cell row {row} col {col} of {image} already labelled on line "
                f"{seen[cell]}"
            )
        seen[cell] = reader.line_num
        extra = {k: v for k, v in record.items() if k not in REQUIRED_COLUMNS and v is not None}
        rows.append(CellLabel(image=image, row=row, col=col, label=label, extra=extra))
    return rows


def read_cell_labels(path: str | Path, classes: Sequence[str]) -> CellLabels:
    """``{image_key: {(row, col): class_index}}`` from a cells CSV (see read_cell_label_rows)."""
    index = {name: i for i, name in enumerate(classes)}
    labels: CellLabels = {}
    for cell in read_cell_label_rows(path, classes):
        labels.setdefault(cell.image, {})[(cell.row, cell.col)] = index[cell.label]
    return labels


def write_cell_labels(path: str | Path, rows: Iterable[CellLabel]) -> Path:
    """Write a cells CSV atomically; extra columns come after the required ones."""
    path = Path(path)
    rows = list(rows)
    extra_columns: list[str] = []
    for cell in rows:
        for name in cell.extra:
            if name not in extra_columns and name not in REQUIRED_COLUMNS:
                extra_columns.append(name)
    with atomic_output(path, "w", encoding="utf-8", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([*REQUIRED_COLUMNS, *extra_columns])
        for cell in rows:
            if cell.row < 0 or cell.col < 0:
                raise SeagrassError(
                    f"cell of {cell.image}: negative row or column ({cell.row}, {cell.col})"
                )
            extras = [cell.extra.get(name, "") for name in extra_columns]
            writer.writerow([cell.image, cell.row, cell.col, cell.label, *extras])
    return path


def match_images(
    keys: Iterable[str], images: Sequence[Path], root: str | Path
) -> tuple[dict[str, Path], list[str]]:
    """Map CSV keys to image files (rule in the module docstring); also the unmatched keys."""
    by_key = {image_key(image, root): image for image in images}
    by_name: dict[str, list[Path]] = {}
    for image in images:
        by_name.setdefault(image.name, []).append(image)
    matched: dict[str, Path] = {}
    missing: list[str] = []
    for key in keys:
        if key in by_key:
            matched[key] = by_key[key]
            continue
        candidates = by_name.get(Path(key).name, [])
        if len(candidates) == 1:
            matched[key] = candidates[0]
        else:
            missing.append(key)
    return matched, missing
