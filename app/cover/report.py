"""The cover report over export records: every image's reviewed and predicted cells,
grouped by survey level, raw and corrected cover with intervals (``ml.cover_stats``).

Pure over ``ImageRecord``s, so it tests without a database. Which reviewed cells the
correction rests on: reviewed cells (not Unclassified) of images the predicting model
was not trained on, where the same image has a prediction to compare with.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from app.cover.schemas import (
    Change,
    Correction,
    CoverReport,
    Figure,
    Level,
    LevelCover,
    SurveyDifference,
)
from app.exports.formats import ExportProject, ImageRecord, resolve_cells
from ml import cover_scales, cover_stats
from ml.classes import ALL_SEAGRASS
from ml.cover_stats import Estimate, ImageCells

INTERVAL = (
    "95 % bootstrap interval over the level's images (over its transects where it has "
    f"{cover_stats.MIN_CLUSTERS} or more), {cover_stats.REPLICATES} resamples; corrected "
    "cover also resamples the reviewed cells the correction rests on"
)


@dataclass(frozen=True)
class Unit:
    """One image as the report sees it."""

    record: ImageRecord
    cells: ImageCells

    @property
    def reviewed(self) -> int:
        return int(self.cells.reviewed.size)


def image_cells(
    project: ExportProject, record: ImageRecord
) -> tuple[ImageCells, list[int], list[int]]:
    """One image's reviewed and predicted cells, and the (reviewed, predicted) pairs its
    cells give the correction."""
    n = len(project.classes)
    reviewed: list[int] = []
    predicted: list[int] = []
    truth: list[int] = []
    guess: list[int] = []
    honest = record.prediction is not None and not record.prediction.trained_on
    for rc in resolve_cells(project, record):
        if rc.label is None or not 0 <= rc.label < n:
            continue  # unlabelled, or Unclassified: in no class
        if (rc.cell.row, rc.cell.col) in record.reviewed:
            reviewed.append(rc.label)
            if honest and rc.probs is not None and len(rc.probs) == n:
                truth.append(rc.label)
                guess.append(int(np.argmax(rc.probs)))
        else:
            predicted.append(rc.label)
    cells = ImageCells(
        np.asarray(reviewed, dtype=np.int64),
        np.asarray(predicted, dtype=np.int64),
        cluster=record.image.transect,
    )
    return cells, truth, guess


def _units(
    project: ExportProject, records: Iterable[ImageRecord]
) -> tuple[list[Unit], np.ndarray, np.ndarray]:
    """Each image's cells, and the (reviewed, predicted) pairs the correction uses."""
    units: list[Unit] = []
    truth: list[int] = []
    guess: list[int] = []
    for record in records:
        cells, t, g = image_cells(project, record)
        truth += t
        guess += g
        units.append(Unit(_light(record), cells))
    return units, np.asarray(truth, dtype=np.int64), np.asarray(guess, dtype=np.int64)


def _light(record: ImageRecord) -> ImageRecord:
    """The record without its cells and probabilities: the report keeps only names."""
    return ImageRecord(record.image)


def _key(level: Level, unit: Unit) -> tuple[object, ...]:
    image = unit.record.image
    return {
        "project": (),
        "survey": (image.survey,),
        "site": (image.site,),
        "site_survey": (image.site, image.survey),
        "transect": (image.site, image.survey, image.transect),
        "image": (image.id,),
    }[level]


def _seed(level: str, key: tuple[object, ...]) -> int:
    return zlib.crc32(repr((level, key)).encode())


def _figure(
    mean: float,
    se: float | None,
    low: float | None,
    high: float | None,
    bounds: Sequence[float] | None,
) -> Figure:
    shown = round(mean, 4)  # the class of the mean as shown: 30.0 on 10-30 is in 10-30
    return Figure(
        mean=shown,
        se=None if se is None else round(se, 4),
        low=None if low is None else round(low, 4),
        high=None if high is None else round(high, 4),
        cover_class=None
        if bounds is None
        else cover_stats.cover_class(min(100.0, max(0.0, shown)), bounds),
    )


def _figures(
    est: Estimate,
    project: ExportProject,
    groups: Mapping[str, Sequence[int]],
    cover_classes: bool,
    skip: frozenset[int] = frozenset(),
) -> dict[str, Figure | None]:
    """Per class and group; None for one resting on a class in ``skip`` or no cells."""
    bounds = project.cover_bounds if cover_classes else None
    out: dict[str, Figure | None] = {}
    if est.images == 0:
        return dict.fromkeys([*project.classes, *groups], None)
    for index, name in enumerate(project.classes):
        if index in skip:
            out[name] = None
            continue
        se = float(est.se[index]) if est.se is not None else None
        low = float(est.low[index]) if est.low is not None else None
        high = float(est.high[index]) if est.high is not None else None
        out[name] = _figure(float(est.mean[index]), se, low, high, bounds)
    for name, members in groups.items():
        if skip & set(members):
            out[name] = None
            continue
        g = est.group(members)
        out[name] = _figure(g.mean, g.se, g.low, g.high, bounds)
    return out


@dataclass(frozen=True)
class Prepared:
    units: list[Unit]
    correction: cover_stats.Correction | None
    groups: dict[str, list[int]]


def prepare(
    project: ExportProject,
    records: Iterable[ImageRecord],
    groups: Mapping[str, Sequence[str]] | None = None,
) -> Prepared:
    units, truth, guess = _units(project, records)
    correction = cover_stats.estimate_correction(truth, guess, len(project.classes))
    return Prepared(units, correction, class_groups(project, groups or project.groups))


def class_groups(
    project: ExportProject, groups: Mapping[str, Sequence[str]] | None
) -> dict[str, list[int]]:
    """All seagrass (every class but the background, index 0) and the project's own
    groups, as class indices; names not in the class list are left out."""
    index = {name: i for i, name in enumerate(project.classes)}
    out = {ALL_SEAGRASS: list(range(1, len(project.classes)))}
    for name, members in (groups or {}).items():
        if name in index or name == ALL_SEAGRASS:
            continue  # a group may not shadow a class
        found = [index[m] for m in members if m in index]
        if found:
            out[name] = found
    return out


def _correction_body(project: ExportProject, prepared: Prepared) -> Correction:
    correction = prepared.correction
    if correction is None:
        return Correction(
            cells=0,
            cells_per_class=dict.fromkeys(project.classes, 0),
            uncorrected_classes=list(project.classes),
            note=(
                "No correction: no reviewed cell on an image the model was not trained on "
                "has a prediction to compare with. Review cells of predicted images to "
                "correct cover for the model's errors."
            ),
        )
    missing = [project.classes[i] for i in correction.uncorrected_classes]
    note = (
        f"Corrected for the model's confusions, estimated from {correction.cells} reviewed cells."
    )
    if missing:
        note += (
            f" No reviewed cell of {', '.join(missing)}: no correction for "
            f"{'it' if len(missing) == 1 else 'them'} (nor for groups holding "
            f"{'it' if len(missing) == 1 else 'them'})."
        )
    per_class = correction.cells_per_class
    return Correction(
        cells=correction.cells,
        cells_per_class={n: int(per_class[i]) for i, n in enumerate(project.classes)},
        uncorrected_classes=missing,
        note=note,
    )


def _level_cover(
    level: Level,
    members: list[Unit],
    project: ExportProject,
    prepared: Prepared,
    cover_classes: bool,
) -> tuple[LevelCover, Estimate, Estimate | None]:
    n = len(project.classes)
    first = members[0].record.image
    key = _key(level, members[0])
    seed = _seed(level, key)
    cells = [u.cells for u in members]
    raw = cover_stats.level_cover(cells, n, None, seed=seed)
    corrected = (
        cover_stats.level_cover(cells, n, prepared.correction, seed=seed)
        if prepared.correction is not None
        else None
    )
    skip = (
        frozenset(prepared.correction.uncorrected_classes)
        if prepared.correction is not None
        else frozenset()
    )
    shown = LevelCover(
        level=level,
        site=first.site if level in ("site", "site_survey", "transect", "image") else None,
        survey=first.survey if level in ("survey", "site_survey", "transect", "image") else None,
        survey_date=first.survey_date
        if level in ("survey", "site_survey", "transect", "image")
        else None,
        transect=first.transect if level in ("transect", "image") else None,
        image_id=first.id if level == "image" else None,
        image=first.filename if level == "image" else None,
        images=raw.images,
        units=raw.units,
        unit="transect" if raw.unit == "transect" else "image",
        cells=raw.cells,
        cells_reviewed=sum(u.reviewed for u in members),
        note=raw.note,
        raw=_figures(raw, project, prepared.groups, cover_classes),
        corrected=None
        if corrected is None
        else _figures(corrected, project, prepared.groups, cover_classes, skip),
    )
    return shown, raw, corrected


def _grouped(level: Level, units: Sequence[Unit]) -> dict[tuple[object, ...], list[Unit]]:
    out: dict[tuple[object, ...], list[Unit]] = {}
    for unit in units:
        if level == "transect" and unit.record.image.transect is None:
            continue  # images on no transect belong to no transect row
        out.setdefault(_key(level, unit), []).append(unit)
    return out


def _order(item: LevelCover) -> tuple[object, ...]:
    """Sites by name, surveys by date (undated last, by name); the unnamed last."""
    return (
        item.site is None,
        item.site or "",
        item.survey_date is None and item.survey is not None,
        item.survey is None,
        item.survey_date.isoformat() if item.survey_date else "",
        item.survey or "",
        item.transect or "",
        item.image_id or 0,
    )


def build(
    project: ExportProject,
    prepared: Prepared,
    levels: Sequence[Level],
    *,
    cover_classes: bool = False,
) -> CoverReport:
    shown: list[LevelCover] = []
    for level in levels:
        rows = [
            _level_cover(level, members, project, prepared, cover_classes)[0]
            for members in _grouped(level, prepared.units).values()
        ]
        shown.extend(sorted(rows, key=_order))
    return CoverReport(
        classes=list(project.classes),
        groups={g: [project.classes[i] for i in m] for g, m in prepared.groups.items()},
        cover_classes=cover_scales.class_names(project.cover_bounds) if cover_classes else None,
        cover_scale=cover_scales.scale_text(project.cover_bounds) if cover_classes else None,
        interval=INTERVAL,
        correction=_correction_body(project, prepared),
        levels=shown,
    )


def _changes(
    first: Estimate, second: Estimate, project: ExportProject, prepared: Prepared, skip: set[int]
) -> dict[str, Change | None]:
    named = {name: [i] for i, name in enumerate(project.classes)}
    out: dict[str, Change | None] = {}
    for name, members in {**named, **prepared.groups}.items():
        if skip & set(members) or first.images == 0 or second.images == 0:
            out[name] = None
            continue
        d = cover_stats.difference(first, second, members)
        out[name] = Change(
            change=round(d.change, 4),
            low=None if d.low is None else round(d.low, 4),
            high=None if d.high is None else round(d.high, 4),
            p_value=None if d.p_value is None else round(d.p_value, 4),
        )
    return out


def survey_difference(
    project: ExportProject,
    prepared: Prepared,
    site: str,
    first: str,
    second: str,
    *,
    cover_classes: bool = False,
) -> SurveyDifference | None:
    """Cover at ``site`` in survey ``second`` minus survey ``first``; None when the site
    has no image in one of them."""
    by_key = _grouped("site_survey", prepared.units)
    a, b = by_key.get((site, first)), by_key.get((site, second))
    if not a or not b:
        return None
    shown_a, raw_a, cor_a = _level_cover("site_survey", a, project, prepared, cover_classes)
    shown_b, raw_b, cor_b = _level_cover("site_survey", b, project, prepared, cover_classes)
    skip = set(prepared.correction.uncorrected_classes) if prepared.correction else set()
    raw = _changes(raw_a, raw_b, project, prepared, set())
    corrected = (
        _changes(cor_a, cor_b, project, prepared, skip)
        if cor_a is not None and cor_b is not None
        else None
    )
    note = (
        "Change in percentage points, second survey minus first, with its 95 % bootstrap "
        "interval and a two-sided p-value for no change. An interval that does not hold 0 "
        "is a change the data support."
    )
    if raw_a.low is None or raw_b.low is None:
        note = "One survey has a single image at this site: no interval and no test. " + note
    return SurveyDifference(
        site=site,
        first=shown_a,
        second=shown_b,
        raw={k: v for k, v in raw.items() if v is not None},
        corrected=corrected,
        note=note,
    )
