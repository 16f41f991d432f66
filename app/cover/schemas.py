"""The cover report's bodies: figures per class and group at every survey level."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, Field

Level = Literal["project", "survey", "site", "site_survey", "transect", "image"]
LEVELS: tuple[Level, ...] = ("project", "survey", "site", "site_survey", "transect", "image")


class Figure(BaseModel):
    """Mean percent cover with its standard error and 95 % interval (percent); the
    spread is null where there is no interval (the level's note says why)."""

    mean: float
    se: float | None
    low: float | None
    high: float | None
    # The cover class the mean falls in (e.g. "5-25"), where the project reports them.
    cover_class: str | None = None


class LevelCover(BaseModel):
    level: Level
    site: str | None = None
    survey: str | None = None
    survey_date: dt.date | None = None
    transect: str | None = None
    image_id: int | None = None
    image: str | None = None
    images: int = Field(description="images with labelled cells: the sample size")
    units: int = Field(description="what the interval resampled: images, or transects")
    unit: Literal["image", "transect"]
    cells: int
    cells_reviewed: int
    note: str | None = Field(None, description="why there is no interval, when there is none")
    raw: dict[str, Figure | None]
    # Null when nothing corrects cover (no reviewed cell the model also predicted); a
    # class or group is null when a class in it has no reviewed cell.
    corrected: dict[str, Figure | None] | None


class Correction(BaseModel):
    cells: int = Field(description="reviewed cells the correction rests on")
    cells_per_class: dict[str, int]
    uncorrected_classes: list[str]
    note: str


class CoverReport(BaseModel):
    classes: list[str]
    groups: dict[str, list[str]]
    cover_classes: list[str] | None
    cover_scale: str | None = Field(
        None, description="which scale the cover classes are on, in words, with its classes"
    )
    interval: str
    correction: Correction
    levels: list[LevelCover]


class Change(BaseModel):
    """Cover in the second survey minus the first, percentage points."""

    change: float
    low: float | None
    high: float | None
    p_value: float | None


class SurveyDifference(BaseModel):
    site: str
    first: LevelCover
    second: LevelCover
    raw: dict[str, Change]
    corrected: dict[str, Change | None] | None
    note: str
