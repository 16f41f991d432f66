"""Model registry bodies."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from app.deps import BodyId
from app.modelversions.models import ModelKind


class ModelVersionOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    project_id: int
    kind: str
    parent_id: int | None
    status: str
    classes: list[str]
    components: list[int]
    hyperparameters: dict[str, Any]
    metrics: dict[str, Any]
    file_sha256: str | None
    file_size: int | None
    promoted_by: int | None
    promoted_at: dt.datetime | None
    created_by: int | None
    created_at: dt.datetime
    job_id: int | None
    note: str


class ModelVersionDetail(ModelVersionOut):
    training_set: dict[str, Any]


class RollbackRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: ModelKind


class EnsembleRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    component_ids: list[BodyId] = Field(min_length=2, max_length=8)
