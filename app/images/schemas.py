"""Request and response bodies of the image endpoints."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.deps import BodyId
from app.images.mappable import UnmappableKind
from app.labels.schemas import CellRead

ReviewState = Literal["none", "partly", "reviewed"]


class ImageRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    project_id: int
    sha256: str
    original_filename: str
    folder: str | None = None
    width: int
    height: int
    size_bytes: int
    mime: str
    site: str | None
    latitude: float | None
    longitude: float | None
    depth: float | None
    taken_at: dt.datetime | None
    survey_id: int | None = None
    # The survey's name (its id is survey_id).
    survey: str | None = None
    transect: str | None = None
    uploaded_by: int | None
    created_at: dt.datetime
    labels_version: int
    label: int | None = None
    label_name: str | None = None
    cells_reviewed: int = 0
    review_state: ReviewState = "none"
    # Why no model can map this photo ("too_small" for the grid, or "unreadable"),
    # in words for people; both null for a photo that can be predicted.
    unmappable: UnmappableKind | None = None
    unmappable_reason: str | None = None


class ImageDetail(ImageRead):
    grid_rows: int
    grid_cols: int
    label_set_by: int | None = None
    label_set_at: dt.datetime | None = None
    cells: list[CellRead]
    for_scoring: bool = Field(
        default=False,
        description="set aside for scoring: its reviewed cells score new models and are "
        "never used to train",
    )


class ImagePage(BaseModel):
    items: list[ImageRead]
    # Pass as `cursor` for the next page; null on the last page.
    next_cursor: str | None


class ImageUpdate(BaseModel):
    site: str | None = Field(default=None, max_length=200)
    latitude: float | None = Field(default=None, ge=-90, le=90)
    longitude: float | None = Field(default=None, ge=-180, le=180)
    depth: float | None = Field(default=None, ge=-12000, le=12000)
    taken_at: dt.datetime | None = None
    # A survey by name, made when the project has none of that name; null clears.
    survey: str | None = Field(default=None, max_length=200)
    transect: str | None = Field(default=None, max_length=200)


class ImageBulkUpdate(ImageUpdate):
    """The same metadata for many images; fields left out stay as they are, null clears."""

    image_ids: list[BodyId] = Field(min_length=1, max_length=10000)


class ImageBulkUpdated(BaseModel):
    updated: int


class FileOutcome(BaseModel):
    index: int
    filename: str
    status: Literal["stored", "duplicate", "rejected"]
    reason: str | None = None
    image_id: int | None = None
    sha256: str | None = None
    size_bytes: int
    # Set on a stored photo that no model can map (too small for the project's grid).
    unmappable_reason: str | None = None


class MetadataProblem(BaseModel):
    line: int
    filename: str | None = None
    problem: str


class MetadataReport(BaseModel):
    rows: int
    matched: int
    # The CSV lines that matched an image, so a client sending the CSV with each of
    # several batches can add up what matched over all of them.
    matched_lines: list[int] = Field(default_factory=list)
    problems: list[MetadataProblem]


class UploadResult(BaseModel):
    files: list[FileOutcome]
    metadata: MetadataReport | None = None


class SiteRead(BaseModel):
    # None: the images that have no site.
    name: str | None
    images: int
    surveys: int
    transects: int


class SiteRename(BaseModel):
    """Give every image of site ``name`` the site ``new_name`` (null: no site)."""

    name: str = Field(min_length=1, max_length=200)
    new_name: str | None = Field(max_length=200)


class SiteRenamed(BaseModel):
    updated: int


class SurveyRead(BaseModel):
    id: int
    name: str
    # None: a named visit nobody dated yet.
    date: dt.date | None
    images: int


class SurveyCreate(BaseModel):
    name: str = Field(min_length=1, max_length=200)
    date: dt.date | None = None


class SurveyUpdate(BaseModel):
    name: str | None = Field(default=None, min_length=1, max_length=200)
    date: dt.date | None = None


class SurveysByDate(BaseModel):
    """Images without a survey put in the survey of the day they were taken."""

    moved: int
    surveys: list[SurveyRead]


class SurveyChange(BaseModel):
    """One row of a surveys edit: a field left out stays as it is; a null date clears it.
    The date is text so a malformed one is reported on its row."""

    id: BodyId
    name: str | None = Field(default=None, max_length=400)
    date: str | None = Field(default=None, max_length=40, description="ISO date, 2026-03-14")


class SurveysEdit(BaseModel):
    surveys: list[SurveyChange] = Field(min_length=1, max_length=1000)


class SurveysEdited(BaseModel):
    updated: int
    surveys: list[SurveyRead]


class Unplaced(BaseModel):
    """How many of a project's images lack each part of the survey structure."""

    images: int
    no_site: int
    no_survey: int
    no_transect: int
