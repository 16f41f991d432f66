"""Export formats as pure functions over plain records, so they test without a database.

Every exporter takes the project and an iterable of ``ImageRecord`` (one image with its
reviewed cells and its prediction) and yields text chunks, so the service can stream
a survey of any size without holding the whole export in memory.

A cell's label is the reviewed label where a reviewer set one, else the argmax of the
image's prediction; the ``source`` column says which (``human`` / ``model``). Cover
tables say per image whether they come from reviews, predictions or both. Cells a
reviewer marked Unclassified (hidden by a fish or the frame) are named so in the cell
tables, left out of cover, COCO and CoralNet, and counted as a share in the cover tables.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from app.labels.models import UNCLASSIFIED, UNCLASSIFIED_NAME
from app.predictions.service import image_uncertainty
from ml.cover_stats import DEFAULT_COVER_CLASSES
from ml.errors import GridError
from ml.grid import Cell, grid_cells
from ml.metrics import percent_cover

# Excel and LibreOffice run text starting with these as formulas (CSV injection).
_FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
# A cell's columns: its grid position and pixel box, named as ``ml.grid.Cell`` names them.
_CELL_COLUMNS = tuple(f.name for f in fields(Cell))
# Column names carry their unit: pixels for boxes and sizes, percent for cover and
# shares (docs/exports.md lists every column; a test checks it stays complete).
_PIXEL_FIELDS = frozenset({"x", "y", "w", "h"})
_CELL_HEADER = tuple(f"{name}_px" if name in _PIXEL_FIELDS else name for name in _CELL_COLUMNS)
COVER_PREFIX = "cover_pct_"
UNCLASSIFIED_PCT = "unclassified_pct"


@dataclass(frozen=True)
class ExportProject:
    id: int
    name: str
    classes: Sequence[str]
    rows: int
    cols: int
    # The project's named groups of classes, whether it reports cover classes, and the
    # percent edges of its classes.
    groups: Mapping[str, Sequence[str]] | None = None
    cover_classes: bool = False
    cover_bounds: tuple[float, ...] = DEFAULT_COVER_CLASSES


@dataclass(frozen=True)
class ReviewedCell:
    """A reviewer's label for one cell (class index)."""

    label: int
    source: str = "human"
    model_version: str | None = None


@dataclass(frozen=True)
class ExportPrediction:
    """One model version's grid of class probabilities, row-major (rows*cols x C)."""

    model_version: str
    probs: Sequence[Sequence[float]]
    # True when the image was in the model's training set: its reviewed cells then say
    # nothing honest about the model's errors, so cover correction leaves them out.
    trained_on: bool = False


@dataclass(frozen=True)
class ExportImage:
    id: int
    filename: str
    width: int
    height: int
    site: str | None = None
    latitude: float | None = None
    longitude: float | None = None
    depth: float | None = None
    taken_at: dt.datetime | None = None
    image_label: int | None = None
    # Why no model can map the photo (app.images.mappable); None when one can.
    unmappable_reason: str | None = None
    survey: str | None = None
    survey_date: dt.date | None = None
    transect: str | None = None


@dataclass(frozen=True)
class ImageRecord:
    image: ExportImage
    reviewed: dict[tuple[int, int], ReviewedCell] = field(default_factory=dict)
    prediction: ExportPrediction | None = None


@dataclass(frozen=True)
class ResolvedCell:
    """A cell with its box and the label that exports use."""

    cell: Cell
    label: int | None
    source: str | None
    model_version: str | None
    probs: Sequence[float] | None


def resolve_cells(project: ExportProject, record: ImageRecord) -> list[ResolvedCell]:
    """Every cell of the image's grid: reviewed label where present, else prediction."""
    image = record.image
    try:
        cells = grid_cells(image.width, image.height, project.rows, project.cols)
    except GridError:
        return []  # an image smaller than the grid has no cells to export
    prediction = record.prediction
    if prediction is not None and len(prediction.probs) != len(cells):
        prediction = None  # predicted on another grid: not usable for this one
    out = []
    for index, cell in enumerate(cells):
        probs = prediction.probs[index] if prediction is not None else None
        reviewed = record.reviewed.get((cell.row, cell.col))
        if reviewed is not None:
            out.append(
                ResolvedCell(cell, reviewed.label, reviewed.source, reviewed.model_version, probs)
            )
        elif prediction is not None and probs is not None and len(probs) > 0:
            out.append(
                ResolvedCell(cell, int(np.argmax(probs)), "model", prediction.model_version, probs)
            )
        else:
            out.append(ResolvedCell(cell, None, None, None, None))
    return out


def _text(value: str | None) -> str:
    if value is None:
        return ""
    return "'" + value if value.startswith(_FORMULA_PREFIXES) else value


def _number(value: float | int | None) -> str:
    return "" if value is None else repr(value) if isinstance(value, float) else str(value)


def _class_name(project: ExportProject, label: int | None) -> str:
    if label is None:
        return ""
    if label == UNCLASSIFIED:
        return UNCLASSIFIED_NAME
    if 0 <= label < len(project.classes):
        return _text(project.classes[label])
    return str(label)


def _image_header(label: str) -> list[str]:
    """The names of ``_image_columns``; ``label`` names the tag's column."""
    return ["image_id", "image", label, "site", "latitude", "longitude"]


def _image_columns(project: ExportProject, image: ExportImage) -> list[str]:
    """id, file name, tag, site, latitude, longitude: the first columns of image rows."""
    return [
        str(image.id),
        _text(image.filename),
        _class_name(project, image.image_label),
        _text(image.site),
        _number(image.latitude),
        _number(image.longitude),
    ]


class _CsvLines:
    """Turns rows into CSV text one row at a time."""

    def __init__(self) -> None:
        self._buffer = io.StringIO()
        self._writer = csv.writer(self._buffer, lineterminator="\n")

    def __call__(self, row: Sequence[str]) -> str:
        self._writer.writerow(row)
        text = self._buffer.getvalue()
        self._buffer.seek(0)
        self._buffer.truncate()
        return text


def _class_columns(project: ExportProject, prefix: str) -> list[str]:
    return [prefix + _text(name) for name in project.classes]


def cells_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """One row per grid cell: box, label, source, model version, class probabilities."""
    line = _CsvLines()
    head = ["image_id", "image", *_CELL_HEADER, "label", "source", "model_version"]
    yield line([*head, *_class_columns(project, "prob_")])
    for record in records:
        image = record.image
        for rc in resolve_cells(project, record):
            c = rc.cell
            probs = [_number(float(p)) for p in rc.probs] if rc.probs is not None else []
            probs += [""] * (len(project.classes) - len(probs))
            yield line(
                [
                    str(image.id),
                    _text(image.filename),
                    *(str(getattr(c, name)) for name in _CELL_COLUMNS),
                    _class_name(project, rc.label),
                    rc.source or "",
                    _text(rc.model_version),
                    *probs[: len(project.classes)],
                ]
            )


def image_labels_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """One row per image with its image-level label (empty when untagged) and metadata."""
    line = _CsvLines()
    yield line([*_image_header("label"), "depth", "taken_at", "width_px", "height_px"])
    for record in records:
        image = record.image
        yield line(
            [
                *_image_columns(project, image),
                _number(image.depth),
                image.taken_at.isoformat() if image.taken_at else "",
                str(image.width),
                str(image.height),
            ]
        )


@dataclass(frozen=True)
class ImageCover:
    """Percent cover of one image over its labelled cells (cells count equally, as in
    ml.metrics.percent_cover); Unclassified cells count in no class."""

    record: ImageRecord
    cover: list[float] | None  # percent per class; None when no cell has a class
    source: str  # "reviewed", "prediction", "reviewed+prediction" or "none"
    cells_reviewed: int
    cells_labelled: int
    cells_total: int
    model_version: str | None
    cells_unclassified: int = 0
    # The prediction's image uncertainty (0 certain .. 1 uniform); None unpredicted.
    uncertainty: float | None = None

    @property
    def unclassified_share(self) -> float:
        """Percent of the image's cells marked Unclassified."""
        return 100.0 * self.cells_unclassified / self.cells_total if self.cells_total else 0.0


def image_cover(project: ExportProject, record: ImageRecord) -> ImageCover:
    resolved = resolve_cells(project, record)
    labelled = [rc for rc in resolved if rc.label is not None]
    reviewed = sum(1 for rc in labelled if (rc.cell.row, rc.cell.col) in record.reviewed)
    predicted = len(labelled) - reviewed
    source = (
        "none"
        if not labelled
        else "reviewed"
        if predicted == 0
        else "prediction"
        if reviewed == 0
        else "reviewed+prediction"
    )
    cover: list[float] | None = None
    n = len(project.classes)
    labels = [rc.label for rc in labelled if rc.label is not None and 0 <= rc.label < n]
    if labels:
        cover = [float(v) for v in percent_cover(np.asarray(labels, dtype=np.int64), n)]
    probs = [rc.probs for rc in resolved if rc.probs is not None]
    return ImageCover(
        record=record,
        cover=cover,
        source=source,
        cells_reviewed=reviewed,
        cells_labelled=len(labelled),
        cells_total=len(resolved),
        model_version=record.prediction.model_version if record.prediction and predicted else None,
        cells_unclassified=sum(1 for rc in labelled if rc.label == UNCLASSIFIED),
        uncertainty=image_uncertainty(np.asarray(probs)) if probs else None,
    )


def _percent(value: float) -> str:
    return f"{value:.4f}"


def cover_per_image_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """Percent cover per class per image, and where the labels came from."""
    line = _CsvLines()
    yield line(
        [
            *_image_header("image_label"),
            "source",
            "cells_reviewed",
            "cells_labelled",
            "cells_total",
            "model_version",
            "uncertainty",
            *_class_columns(project, COVER_PREFIX),
            "cells_unclassified",
            UNCLASSIFIED_PCT,
            "cannot_map",
        ]
    )
    for record in records:
        ic = image_cover(project, record)
        covers = (
            [_percent(v) for v in ic.cover] if ic.cover is not None else [""] * len(project.classes)
        )
        image = record.image
        yield line(
            [
                *_image_columns(project, image),
                ic.source,
                str(ic.cells_reviewed),
                str(ic.cells_labelled),
                str(ic.cells_total),
                _text(ic.model_version),
                _percent(ic.uncertainty) if ic.uncertainty is not None else "",
                *covers,
                str(ic.cells_unclassified),
                _percent(ic.unclassified_share),
                _text(image.unmappable_reason),
            ]
        )


def cover_per_site_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """Mean percent cover per class per site (each labelled image weighs the same).

    Images without a site are grouped under an empty site name.
    """
    n = len(project.classes)
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, dict[str, int]] = {}
    for record in records:
        ic = image_cover(project, record)
        site = record.image.site or ""
        tally = counts.setdefault(
            site,
            {
                "images": 0,
                "labelled": 0,
                "reviewed": 0,
                "prediction": 0,
                "reviewed+prediction": 0,
                "cells": 0,
                "unclassified": 0,
                "unmappable": 0,
            },
        )
        tally["images"] += 1
        tally["unmappable"] += record.image.unmappable_reason is not None
        tally["cells"] += ic.cells_total
        tally["unclassified"] += ic.cells_unclassified
        if ic.cover is None:
            continue
        tally["labelled"] += 1
        tally[ic.source] += 1
        sums[site] = sums.get(site, np.zeros(n)) + np.asarray(ic.cover)
    line = _CsvLines()
    yield line(
        [
            "site",
            "images",
            "images_labelled",
            "images_reviewed",
            "images_prediction",
            "images_mixed",
            "source",
            *_class_columns(project, COVER_PREFIX),
            UNCLASSIFIED_PCT,
            "images_unmappable",
        ]
    )
    for site in sorted(counts):
        tally = counts[site]
        labelled = tally["labelled"]
        kinds = [k for k in ("reviewed", "prediction", "reviewed+prediction") if tally[k]]
        source = "none" if not kinds else kinds[0] if len(kinds) == 1 else "reviewed+prediction"
        covers = [_percent(v) for v in sums[site] / labelled] if labelled else [""] * n
        yield line(
            [
                _text(site),
                str(tally["images"]),
                str(labelled),
                str(tally["reviewed"]),
                str(tally["prediction"]),
                str(tally["reviewed+prediction"]),
                source,
                *covers,
                _percent(100.0 * tally["unclassified"] / tally["cells"] if tally["cells"] else 0.0),
                str(tally["unmappable"]),
            ]
        )


def coralnet_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """CoralNet point annotations: one point per labelled cell, at the cell centre.

    Row and Column are pixel coordinates (y, x) in the full-size image, as CoralNet's
    annotation upload expects.
    """
    line = _CsvLines()
    yield line(["Name", "Row", "Column", "Label"])
    for record in records:
        for rc in resolve_cells(project, record):
            if rc.label is None or rc.label == UNCLASSIFIED:
                continue  # CoralNet's label sets have no "hidden" label
            c = rc.cell
            yield line(
                [
                    _text(record.image.filename),
                    str(c.y + c.h // 2),
                    str(c.x + c.w // 2),
                    _class_name(project, rc.label),
                ]
            )


def coco_json(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """COCO instances JSON: each labelled cell is a polygon annotation of its class.

    Category ids are the class index + 1 (COCO reserves 0). Streamed in pieces; the
    images and annotations arrays are written as records arrive.
    """
    categories = [
        {"id": index + 1, "name": name, "supercategory": "background" if index == 0 else "seagrass"}
        for index, name in enumerate(project.classes)
    ]
    head = {
        "info": {
            "description": f"Seagrass project {project.name}: {project.rows} x "
            f"{project.cols} patch grid",
            "version": "1.0",
            "date_created": dt.datetime.now(dt.UTC).isoformat(),
        },
        "licenses": [],
        "categories": categories,
    }
    yield json.dumps(head)[:-1]  # leave the object open
    # Annotations (rows x cols per image) stream out as they are made; the much smaller
    # image entries are held and written after them (key order means nothing in JSON).
    images: list[str] = []
    yield ', "annotations": ['
    next_id = 1
    for record in records:
        image = record.image
        images.append(
            json.dumps(
                {
                    "id": image.id,
                    "file_name": image.filename,
                    "width": image.width,
                    "height": image.height,
                }
            )
        )
        for rc in resolve_cells(project, record):
            if rc.label is None or not 0 <= rc.label < len(project.classes):
                continue
            c = rc.cell
            x0, y0, x1, y1 = c.x, c.y, c.x + c.w, c.y + c.h
            ann: dict[str, object] = {
                "id": next_id,
                "image_id": image.id,
                "category_id": rc.label + 1,
                "segmentation": [[x0, y0, x1, y0, x1, y1, x0, y1]],
                "bbox": [x0, y0, c.w, c.h],
                "area": c.w * c.h,
                "iscrowd": 0,
                "attributes": {
                    "row": c.row,
                    "col": c.col,
                    "source": rc.source,
                    "model_version": rc.model_version,
                },
            }
            if rc.probs is not None and rc.source == "model":
                score = float(rc.probs[rc.label])
                ann["score"] = score if math.isfinite(score) else None
            yield ("" if next_id == 1 else ", ") + json.dumps(ann)
            next_id += 1
    yield '], "images": ['
    yield ", ".join(images)
    yield "]}"


def geojson(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """GeoJSON points for images with coordinates, with percent cover per class."""
    yield '{"type": "FeatureCollection", "features": ['
    first = True
    for record in records:
        image = record.image
        if image.latitude is None or image.longitude is None:
            continue
        ic = image_cover(project, record)
        properties: dict[str, object] = {
            "image_id": image.id,
            "image": image.filename,
            "site": image.site,
            "depth": image.depth,
            "taken_at": image.taken_at.isoformat() if image.taken_at else None,
            "image_label": project.classes[image.image_label]
            if image.image_label is not None and 0 <= image.image_label < len(project.classes)
            else None,
            "source": ic.source,
            "cells_reviewed": ic.cells_reviewed,
            "cells_labelled": ic.cells_labelled,
            "cells_unclassified": ic.cells_unclassified,
            UNCLASSIFIED_PCT: round(ic.unclassified_share, 4),
            "model_version": ic.model_version,
        }
        for index, name in enumerate(project.classes):
            properties[f"{COVER_PREFIX}{name}"] = (
                round(ic.cover[index], 4) if ic.cover is not None else None
            )
        feature = {
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [image.longitude, image.latitude]},
            "properties": properties,
        }
        yield ("" if first else ", ") + json.dumps(feature)
        first = False
    yield "]}"
