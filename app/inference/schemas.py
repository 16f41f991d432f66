"""Request and response bodies of the inference endpoints."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from app.predictions.schemas import CoverSummary, Novelty


class Patch(BaseModel):
    row: int
    col: int
    x: int
    y: int
    w: int
    h: int
    label: str
    probs: list[float]


class ModelUsed(BaseModel):
    id: int
    kind: str
    status: str
    file_sha256: str | None


class PredictResponse(BaseModel):
    """The prediction JSON (see ml.image_prediction) plus which models answered."""

    image: str
    width: int
    height: int
    rows: int
    cols: int
    classes: list[str]
    patches: list[Patch]
    cover: CoverSummary
    novelty: Novelty
    project_id: int
    model_versions: list[ModelUsed]
    inference_ms: float
    overlay_png: str | None = Field(default=None, description="base64 PNG with overlay=true")


class BatchRequest(BaseModel):
    """JSON form of ``POST /predict/jobs``: stored images of one project."""

    model_config = ConfigDict(extra="forbid")

    project_id: int = Field(ge=1, le=2**31 - 1)
    image_ids: list[int] = Field(min_length=1, max_length=100_000)
    model_version_id: int | None = Field(default=None, ge=1, le=2**31 - 1)


class BatchJob(BaseModel):
    id: int
    project_id: int
    state: str
    progress: float
    message: str
    error: str | None
    model_version_id: int | None
    image_ids: list[int]
    uploads: list[dict[str, Any]] | None = None
    created_at: dt.datetime
    finished_at: dt.datetime | None
    results_expire_at: dt.datetime | None
    results_url: str


class BatchResults(BaseModel):
    job_id: int
    model_version_id: int
    expires_at: dt.datetime | None
    items: list[dict[str, Any]]
    failed: list[dict[str, Any]]
    missing: list[int]
    uploads: list[dict[str, Any]] | None = None
