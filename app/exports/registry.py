"""Every export by name: its file name, media type and renderer. The cover tables come
from ``app.cover.tables`` (they add the survey structure, intervals and corrected cover
to the plain formats of ``app.exports.formats``)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from app.cover import tables
from app.exports.formats import (
    ExportProject,
    ImageRecord,
    cells_csv,
    coco_json,
    coralnet_csv,
    image_labels_csv,
)

Exporter = Callable[[ExportProject, Iterable[ImageRecord]], Iterator[str]]


@dataclass(frozen=True)
class ExportFormat:
    filename: str
    media_type: str
    render: Exporter


EXPORTS: dict[str, ExportFormat] = {
    "cells": ExportFormat("cells.csv", "text/csv", cells_csv),
    "image-labels": ExportFormat("image-labels.csv", "text/csv", image_labels_csv),
    "cover-images": ExportFormat("cover-per-image.csv", "text/csv", tables.cover_per_image_csv),
    "cover-sites": ExportFormat("cover-per-site.csv", "text/csv", tables.cover_per_site_csv),
    "cover-surveys": ExportFormat("cover-per-survey.csv", "text/csv", tables.cover_per_survey_csv),
    "cover-levels": ExportFormat("cover-all-levels.csv", "text/csv", tables.cover_levels_csv),
    "coco": ExportFormat("coco.json", "application/json", coco_json),
    "coralnet": ExportFormat("coralnet-points.csv", "text/csv", coralnet_csv),
    "geojson": ExportFormat("cover.geojson", "application/geo+json", tables.geojson),
}
