"""Request and response bodies of the label endpoints.

Labels may be given as a class index (0 = background) or as a class name.
"""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.deps import MAX_DB_ID, BodyId

LabelValue = int | str
Source = Literal["human", "model"]


class CellRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    row: int
    col: int
    label: int
    source: Source
    reviewed_by: int | None
    reviewed_at: dt.datetime
    model_version_id: int | None
    from_prediction: bool
    # The point import (CoralNet or points CSV) this label came from, if it did.
    point_import_id: int | None = None


class CellsState(BaseModel):
    """An image's reviewed patch labels and the version to base the next write on."""

    image_id: int
    version: int
    # The user whose write made ``version`` (null before any write, or when unknown).
    saved_by: int | None = None
    rows: int
    cols: int
    cells: list[CellRead]


class CellsWritten(CellsState):
    """The state after a write, and the trainings it started under an automatic
    retraining policy ({kind: job id}), so the review screen can say so."""

    trainings_started: dict[str, int] = Field(default_factory=dict)


class CellWrite(BaseModel):
    row: int = Field(ge=0)
    col: int = Field(ge=0)
    # null removes the cell's reviewed label.
    label: LabelValue | None
    source: Source = "human"
    model_version_id: BodyId | None = None
    from_prediction: bool = False


class CellsWrite(BaseModel):
    base_version: int = Field(ge=0, le=MAX_DB_ID, description="The `version` the client last read.")
    cells: list[CellWrite] = Field(min_length=1, max_length=4096)


class ImageLabelWrite(BaseModel):
    label: LabelValue


class ImageLabelRead(BaseModel):
    image_id: int
    label: int | None
    label_name: str | None
    set_by: int | None
    set_at: dt.datetime | None


class BulkImageLabelItem(BaseModel):
    image_id: BodyId
    # null clears the image's label.
    label: LabelValue | None


class BulkImageLabels(BaseModel):
    items: list[BulkImageLabelItem] = Field(min_length=1, max_length=10000)
    only_unlabelled: bool = Field(
        default=False,
        description="Leave images that already have a label as they are (folder tags "
        "applied again on a re-upload fill gaps, never overwrite a reviewer's tag).",
    )


class BulkImageLabelsResult(BaseModel):
    updated: int
    unchanged: int
    # The images whose label this request changed.
    updated_ids: list[int] = Field(default_factory=list)
    labels: list[ImageLabelRead]


class LabelEventRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    image_id: int
    row: int | None
    col: int | None
    old_label: int | None
    new_label: int | None
    source: Source
    model_version_id: int | None
    user_id: int | None
    created_at: dt.datetime
    labels_version: int | None
