"""Prediction bodies."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class ClassCover(BaseModel):
    name: str
    cells: int = Field(description="grid cells whose most probable class this is")
    percent: float = Field(description="share of the image's cells, 0..100")


class UnclassifiedCover(BaseModel):
    cells: int
    percent: float


class CoverSummary(BaseModel):
    """Percent cover of the predicted grid: every cell counts the same, as in the cover
    exports. A model never answers Unclassified, so that count is 0 here."""

    cells: int
    classes: list[ClassCover]
    unclassified: UnclassifiedCover


class ModelNovelty(BaseModel):
    distance: float
    percentile: float
    threshold_distance: float
    training_images: int
    flagged: bool


class Novelty(BaseModel):
    """How unlike the model's training photos this photo is (see docs/api.md)."""

    status: Literal["typical", "unusual", "unknown"] = Field(
        description="unusual: further from the training photos than the threshold "
        "percentile of them; unknown: the model keeps no summary of its training photos"
    )
    flagged: bool
    percentile: float | None = Field(
        description="percent of the training photos closer to their mean than this one"
    )
    distance: float | None
    threshold_percentile: float
    reason: str | None
    models: dict[str, ModelNovelty]


class PredictionOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    image_id: int
    model_version_id: int
    rows: int
    cols: int
    probs: list[Any]
    labels: list[Any]
    uncertainty: float
    margin: float
    novelty: Novelty | None = Field(
        default=None, description="None for predictions stored before it was measured"
    )
    created_at: dt.datetime


class PredictionSummary(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    image_id: int
    model_version_id: int
    uncertainty: float
    margin: float
    created_at: dt.datetime
