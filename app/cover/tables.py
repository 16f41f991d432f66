"""Cover exports with the survey structure: per-site and per-survey tables with sample
sizes, intervals and raw beside corrected cover, and the per-image table and GeoJSON
with each image's survey, transect and corrected cover.

The correction rests on every reviewed cell of the project, so a table can be written
only once every record has been read: the per-image rows are kept as text (small) and
completed at the end; the records themselves are not kept.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator

import numpy as np

from app.cover import report
from app.cover.schemas import Figure, Level, LevelCover
from app.exports import formats
from app.exports.formats import COVER_PREFIX, ExportProject, ImageRecord
from app.images.metadata import METADATA_COLUMNS
from ml import cover_stats

CORRECTED_PREFIX = "corrected_pct_"
# Per class and group, the spread of raw and of corrected cover.
_SPREAD = ("se_pct_", "low_pct_", "high_pct_")
# A row's level, then the metadata columns that name it (site, survey, its date, transect).
_LEVEL_HEAD = [
    "level",
    *(column for column in METADATA_COLUMNS if column in LevelCover.model_fields),
    "images",
    "interval_unit",
    "interval_units",
    "cells_labelled",
    "cells_reviewed",
    "interval_note",
]


def _names(project: ExportProject, prepared: report.Prepared) -> list[str]:
    return [*project.classes, *prepared.groups]


def _stat_header(project: ExportProject, prepared: report.Prepared) -> list[str]:
    names = [formats._text(n) for n in _names(project, prepared)]
    head: list[str] = []
    for prefix, spread in ((COVER_PREFIX, "cover_"), (CORRECTED_PREFIX, "corrected_")):
        head += [prefix + n for n in names]
        for part in _SPREAD:
            head += [spread + part + n for n in names]
    if project.cover_classes:
        head += ["cover_class_" + n for n in names]
        head += ["corrected_class_" + n for n in names]
    return head


def _figure_cells(figure: Figure | None) -> list[str]:
    if figure is None:
        return ["", "", "", ""]
    return [formats._number(v) for v in (figure.mean, figure.se, figure.low, figure.high)]


def _stat_cells(project: ExportProject, prepared: report.Prepared, level: LevelCover) -> list[str]:
    names = _names(project, prepared)
    out: list[str] = []
    for figures in (level.raw, level.corrected or {}):
        columns = [_figure_cells(figures.get(n)) for n in names]
        for part in range(4):
            out += [c[part] for c in columns]
    if project.cover_classes:
        for figures in (level.raw, level.corrected or {}):
            out += [(f.cover_class or "") if (f := figures.get(n)) else "" for n in names]
    return out


def _level_cells(level: LevelCover) -> list[str]:
    return [
        level.level,
        formats._text(level.site),
        formats._text(level.survey),
        level.survey_date.isoformat() if level.survey_date else "",
        formats._text(level.transect),
        str(level.images),
        level.unit,
        str(level.units),
        str(level.cells),
        str(level.cells_reviewed),
        level.note or "",
    ]


def _level_table(
    project: ExportProject, records: Iterable[ImageRecord], levels: list[Level]
) -> Iterator[str]:
    line = formats._CsvLines()
    prepared = report.prepare(project, records)
    built = report.build(project, prepared, levels, cover_classes=project.cover_classes)
    yield line([*_LEVEL_HEAD, *_stat_header(project, prepared), "correction_cells"])
    for level in built.levels:
        yield line(
            [
                *_level_cells(level),
                *_stat_cells(project, prepared, level),
                str(built.correction.cells),
            ]
        )


def cover_per_survey_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """One row per survey, then one per site and survey, then the project's row."""
    return _level_table(project, records, ["survey", "site_survey", "project"])


def cover_levels_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """Every level of the survey structure, transects included, one row each."""
    return _level_table(project, records, ["project", "survey", "site", "site_survey", "transect"])


class _Watched:
    """Passes records on while keeping each one's cells and the correction's pairs."""

    def __init__(self, project: ExportProject) -> None:
        self.project = project
        self.cells: list[cover_stats.ImageCells] = []
        self.records: list[ImageRecord] = []
        self.truth: list[int] = []
        self.guess: list[int] = []

    def __call__(self, records: Iterable[ImageRecord]) -> Iterator[ImageRecord]:
        for record in records:
            cells, truth, guess = report.image_cells(self.project, record)
            self.cells.append(cells)
            self.records.append(ImageRecord(record.image))
            self.truth += truth
            self.guess += guess
            yield record

    def corrected(self) -> tuple[list[np.ndarray | None], cover_stats.Correction | None]:
        n = len(self.project.classes)
        correction = cover_stats.estimate_correction(
            np.asarray(self.truth, dtype=np.int64),
            np.asarray(self.guess, dtype=np.int64),
            n,
        )
        out: list[np.ndarray | None] = []
        for cells in self.cells:
            if correction is None or cells.cells == 0:
                out.append(None)
                continue
            mean = cover_stats.level_cover([cells], n, correction).mean
            mean[correction.uncorrected_classes] = np.nan
            out.append(mean)
        return out, correction


def _rounded(value: float | None) -> float | None:
    return None if value is None or np.isnan(value) else round(value, 4)


def _image_extra(
    project: ExportProject,
    groups: dict[str, list[int]],
    record: ImageRecord,
    cells: cover_stats.ImageCells,
    corrected: np.ndarray | None,
) -> dict[str, object]:
    n = len(project.classes)
    raw = cover_stats.level_cover([cells], n, None).mean if cells.cells else None
    image = record.image
    extra: dict[str, object] = {
        "level": "image",
        "survey": image.survey,
        "survey_date": image.survey_date.isoformat() if image.survey_date else None,
        "transect": image.transect,
    }
    for name, members in groups.items():
        extra[COVER_PREFIX + name] = None if raw is None else round(float(raw[members].sum()), 4)
    named = {name: [index] for index, name in enumerate(project.classes)}
    for name, members in {**named, **groups}.items():
        total = None if corrected is None else float(corrected[members].sum())
        extra[CORRECTED_PREFIX + name] = _rounded(total)
    if project.cover_classes:
        # Each class's raw cover is in the row already (``formats``); its class is not.
        shown: dict[str, object] = {
            COVER_PREFIX + name: None if raw is None else round(float(raw[index]), 4)
            for index, name in enumerate(project.classes)
        }
        shown |= {k: v for k, v in extra.items() if k.startswith((COVER_PREFIX, CORRECTED_PREFIX))}
        for key, value in shown.items():
            extra[key.replace("_pct_", "_class_")] = (
                cover_stats.cover_class(min(100.0, max(0.0, value)), project.cover_bounds)
                if isinstance(value, float)
                else None
            )
    extra["interval_note"] = "one image: no interval (see the per-site and per-survey tables)"
    return extra


def cover_per_image_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """The per-image cover table with each image's survey, transect, group cover and
    corrected cover appended."""
    watched = _Watched(project)
    rows = list(formats.cover_per_image_csv(project, watched(records)))
    corrected, _ = watched.corrected()
    groups = report.class_groups(project, project.groups)
    line = formats._CsvLines()
    keys: list[str] | None = None
    empty = _image_extra(project, groups, ImageRecord(_NO_IMAGE), _NO_CELLS, None)
    keys = list(empty)
    yield rows[0].rstrip("\n") + "," + line([formats._text(k) for k in keys])
    for text, record, cells, fixed in zip(
        rows[1:], watched.records, watched.cells, corrected, strict=True
    ):
        extra = _image_extra(project, groups, record, cells, fixed)
        values = [_plain(extra[k]) for k in keys]
        yield text.rstrip("\n") + "," + line(values)


def _plain(value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return formats._number(value)
    return formats._text(str(value))


_NO_IMAGE = formats.ExportImage(id=0, filename="", width=0, height=0)
_NO_CELLS = cover_stats.ImageCells(np.array([], np.int64), np.array([], np.int64))


def geojson(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """The GeoJSON of images with a position, each image's survey, transect, group and
    corrected cover added to its properties."""
    watched = _Watched(project)
    text = "".join(formats.geojson(project, watched(records)))
    collection = json.loads(text)
    corrected, correction = watched.corrected()
    groups = report.class_groups(project, project.groups)
    by_id = {
        r.image.id: (r, c, f)
        for r, c, f in zip(watched.records, watched.cells, corrected, strict=True)
    }
    for feature in collection["features"]:
        record, cells, fixed = by_id[feature["properties"]["image_id"]]
        feature["properties"].update(_image_extra(project, groups, record, cells, fixed))
    collection["correction_cells"] = correction.cells if correction is not None else 0
    yield json.dumps(collection)


def cover_per_site_csv(project: ExportProject, records: Iterable[ImageRecord]) -> Iterator[str]:
    """The per-site table with each site's sample size, intervals and corrected cover
    appended (images in no site are the row with an empty site)."""
    watched = _Watched(project)
    rows = list(formats.cover_per_site_csv(project, watched(records)))
    units = [report.Unit(r, c) for r, c in zip(watched.records, watched.cells, strict=True)]
    prepared = report.Prepared(
        units, watched.corrected()[1], report.class_groups(project, project.groups)
    )
    built = report.build(project, prepared, ["site"], cover_classes=project.cover_classes)
    by_site = {level.site or "": level for level in built.levels}
    line = formats._CsvLines()
    head = ["level", "interval_unit", "interval_units", "cells_labelled", "cells_reviewed"]
    head += ["interval_note", *_stat_header(project, prepared), "correction_cells"]
    yield rows[0].rstrip("\n") + "," + line(head)
    for text, site in zip(
        rows[1:], sorted({r.image.site or "" for r in watched.records}), strict=True
    ):
        level = by_site[site]
        cells = _level_cells(level)
        extra = [cells[0], *cells[6:], *_stat_cells(project, prepared, level)]
        yield text.rstrip("\n") + "," + line([*extra, str(built.correction.cells)])
