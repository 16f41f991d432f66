"""The cover report over plain records: levels, sample sizes, intervals, correction."""

from __future__ import annotations

import dataclasses
import datetime as dt

import numpy as np

from app.cover import report
from app.exports.formats import (
    ExportImage,
    ExportPrediction,
    ExportProject,
    ImageRecord,
    ReviewedCell,
)

PROJECT = ExportProject(1, "Bay", ["Background", "Ferny", "Strappy"], 4, 5)
# The model calls a third of Ferny cells Background.
MODEL = np.array([[0.95, 0.03, 0.02], [0.33, 0.62, 0.05], [0.05, 0.05, 0.90]])


def _probs(label: int) -> list[float]:
    return [0.8 if k == label else 0.1 for k in range(3)]


def records(seed: int = 0, sites: int = 3, per_level: int = 8) -> tuple[list[ImageRecord], dict]:
    """Sites x two surveys of 4 x 5-cell images; a few images have every cell reviewed."""
    rng = np.random.default_rng(seed)
    out: list[ImageRecord] = []
    truth: dict[tuple[str, str], np.ndarray] = {}
    image_id = 0
    for site in range(sites):
        for survey, day in (("March", dt.date(2026, 3, 1)), ("Sept", dt.date(2026, 9, 1))):
            cover = rng.dirichlet([3, 2, 2])
            truth[(f"S{site}", survey)] = 100 * cover
            for i in range(per_level):
                image_id += 1
                true = rng.choice(3, size=20, p=rng.dirichlet(30 * cover))
                pred = [rng.choice(3, p=MODEL[t]) for t in true]
                probs = [_probs(p) for p in pred]
                reviewed = (
                    {(k // 5, k % 5): ReviewedCell(int(true[k])) for k in range(20)}
                    if i < 3
                    else {}
                )
                out.append(
                    ImageRecord(
                        ExportImage(
                            id=image_id,
                            filename=f"{image_id}.jpg",
                            width=50,
                            height=40,
                            site=f"S{site}",
                            survey=survey,
                            survey_date=day,
                            transect=f"T{i % 4}",
                        ),
                        reviewed,
                        ExportPrediction("seafeats-1", probs),
                    )
                )
    return out, truth


def test_levels_carry_sample_sizes_intervals_and_raw_vs_corrected() -> None:
    recs, _ = records()
    prepared = report.prepare(PROJECT, recs, {"Strappy only": ["Strappy"], "Nope": ["Eel"]})
    built = report.build(PROJECT, prepared, ["project", "site_survey", "transect", "image"])
    assert built.groups == {"All seagrass": ["Ferny", "Strappy"], "Strappy only": ["Strappy"]}
    assert built.correction.cells == 18 * 20 and built.correction.uncorrected_classes == []
    project = built.levels[0]
    assert project.level == "project" and project.images == 48 and project.cells == 48 * 20
    assert project.cells_reviewed == 18 * 20
    figure = project.raw["All seagrass"]
    assert figure is not None and figure.low is not None and figure.high is not None
    assert figure.low < figure.mean < figure.high and figure.se is not None
    site_surveys = [lv for lv in built.levels if lv.level == "site_survey"]
    assert [(lv.site, lv.survey) for lv in site_surveys[:2]] == [("S0", "March"), ("S0", "Sept")]
    # Four transects per site and survey: resampled by transect.
    assert {(lv.unit, lv.units, lv.images) for lv in site_surveys} == {("transect", 4, 8)}
    images = [lv for lv in built.levels if lv.level == "image"]
    assert len(images) == 48
    assert all(lv.note == "one image only: no interval" for lv in images)
    assert all(f is not None and f.low is None for lv in images for f in lv.raw.values())


def test_correction_brings_cover_closer_to_the_truth() -> None:
    recs, truth = records(seed=4, sites=6)
    built = report.build(PROJECT, report.prepare(PROJECT, recs), ["site_survey"])
    raw_error = corrected_error = 0.0
    for lv in built.levels:
        true = truth[(lv.site, lv.survey)]
        assert lv.corrected is not None
        raw = lv.raw["Ferny"]
        corrected = lv.corrected["Ferny"]
        assert raw is not None and corrected is not None
        raw_error += abs(raw.mean - true[1])
        corrected_error += abs(corrected.mean - true[1])
    assert corrected_error < raw_error


def test_no_reviewed_cells_means_no_correction_and_says_so() -> None:
    recs, _ = records(sites=1)
    bare = [ImageRecord(r.image, {}, r.prediction) for r in recs]
    built = report.build(PROJECT, report.prepare(PROJECT, bare), ["site"])
    assert built.correction.cells == 0 and "No correction" in built.correction.note
    assert built.levels[0].corrected is None


def test_a_class_without_reviewed_cells_is_not_corrected() -> None:
    recs, _ = records(sites=1)
    # Reviews that never name Strappy (index 2).
    kept = [
        ImageRecord(r.image, {k: c for k, c in r.reviewed.items() if c.label != 2}, r.prediction)
        for r in recs
    ]
    built = report.build(PROJECT, report.prepare(PROJECT, kept), ["site"])
    assert built.correction.uncorrected_classes == ["Strappy"]
    assert "No reviewed cell of Strappy" in built.correction.note
    corrected = built.levels[0].corrected
    assert corrected is not None
    assert corrected["Strappy"] is None and corrected["All seagrass"] is None
    assert corrected["Ferny"] is not None


def test_trained_on_images_do_not_feed_the_correction() -> None:
    recs, _ = records(sites=1)
    trained = [
        ImageRecord(
            r.image,
            r.reviewed,
            ExportPrediction("seafeats-1", r.prediction.probs, trained_on=True)
            if r.prediction
            else None,
        )
        for r in recs
    ]
    assert report.prepare(PROJECT, trained).correction is None


def test_one_image_and_no_site_or_survey() -> None:
    recs, _ = records(sites=1)
    lone = ImageRecord(
        ExportImage(id=999, filename="lone.jpg", width=50, height=40),
        {},
        ExportPrediction("seafeats-1", [_probs(1)] * 20),
    )
    built = report.build(
        PROJECT, report.prepare(PROJECT, [*recs, lone]), ["site", "survey"], cover_classes=True
    )
    nowhere = [lv for lv in built.levels if lv.site is None and lv.level == "site"]
    assert len(nowhere) == 1 and nowhere[0].images == 1
    assert nowhere[0].note == "one image only: no interval"
    ferny = nowhere[0].raw["Ferny"]
    assert ferny is not None and ferny.mean == 100.0 and ferny.low is None
    assert ferny.cover_class == "75-100"
    assert built.cover_classes == ["0-5", "5-25", "25-50", "50-75", "75-100"]
    assert [lv.survey for lv in built.levels if lv.level == "survey"] == ["March", "Sept", None]


def test_figures_are_classed_on_the_projects_own_scale() -> None:
    recs, _ = records(sites=1)
    own = dataclasses.replace(PROJECT, cover_classes=True, cover_bounds=(0.0, 40.0, 90.0, 100.0))
    built = report.build(own, report.prepare(own, recs), ["project"], cover_classes=True)
    assert built.cover_classes == ["0-40", "40-90", "90-100"]
    assert built.cover_scale == "the project's own scale (0-40, 40-90, 90-100 %)"
    for figure in built.levels[0].raw.values():
        assert figure is not None
        expected = "0-40" if figure.mean <= 40 else "40-90" if figure.mean <= 90 else "90-100"
        assert figure.cover_class == expected
    plain = report.build(own, report.prepare(own, recs), ["project"])
    assert plain.cover_classes is None and plain.cover_scale is None


def test_survey_difference() -> None:
    recs, _truth = records(seed=2, sites=2, per_level=12)
    prepared = report.prepare(PROJECT, recs)
    diff = report.survey_difference(PROJECT, prepared, "S0", "March", "Sept")
    assert diff is not None and diff.corrected is not None
    change = diff.corrected["Ferny"]
    assert change is not None and change.low is not None and change.high is not None
    assert change.low <= change.change <= change.high
    assert change.p_value is not None and 0 <= change.p_value <= 1
    assert diff.first.images == 12 and diff.second.images == 12
    assert report.survey_difference(PROJECT, prepared, "S0", "March", "Never") is None
