"""Retraining policy request and response bodies."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, WithJsonSchema, field_validator

from ml.kinds import ENSEMBLE_MEMBERS


def _retrained_kind(name: str) -> str:
    if name not in ENSEMBLE_MEMBERS:
        raise ValueError(
            f"kind {name!r} is not one automatic retraining trains: {', '.join(ENSEMBLE_MEMBERS)}"
        )
    return name


# What automatic retraining trains: the ensemble's members in the ``ml.kinds`` registry.
KindName = Annotated[
    str,
    AfterValidator(_retrained_kind),
    WithJsonSchema({"type": "string", "enum": list(ENSEMBLE_MEMBERS)}),
]


class PolicyWrite(BaseModel):
    """Fields left out keep their current value."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["manual", "auto"] | None = None
    frozen: bool | None = None
    min_new_cells: int | None = Field(default=None, ge=1, le=10_000_000)
    min_new_image_labels: int | None = Field(default=None, ge=1, le=10_000_000)
    min_new_reviewed_images: int | None = Field(default=None, ge=1, le=10_000_000)
    kinds: list[KindName] | None = Field(
        default=None, min_length=1, max_length=len(ENSEMBLE_MEMBERS)
    )
    # Job parameters per kind, as for POST /jobs (``image_ids`` is not allowed here).
    train_params: dict[KindName, dict[str, Any]] | None = None
    held_out_share: float | None = Field(default=None, ge=0.0, le=0.9)
    auto_promote: bool | None = None
    # A new version must beat the active one's held-out F1 by this many points
    # (negative: accept a slightly worse model, e.g. to always follow the newest labels).
    promote_margin_f1_points: float | None = Field(default=None, ge=-100.0, le=100.0)

    @field_validator("kinds")
    @classmethod
    def _unique(cls, value: list[str] | None) -> list[str] | None:
        if value is not None and len(set(value)) != len(value):
            raise ValueError("a kind appears more than once")
        return value


class KindStatus(BaseModel):
    kind: str
    last_training_job_id: int | None
    last_training_state: str | None
    last_training_at: dt.datetime | None
    # A queued or running training of this kind (never two at once).
    active_job_id: int | None
    new_reviewed_cells: int
    # Images with a newly reviewed (or unreviewed again) cell.
    new_reviewed_images: int
    new_image_labels: int
    cells_needed: int
    reviewed_images_needed: int
    image_labels_needed: int
    due: bool
    reason: str


class NextTraining(BaseModel):
    mode: str
    frozen: bool
    due: bool
    # The project's queued or running training, which holds back any other.
    running_job_id: int | None = None
    summary: str
    kinds: list[KindStatus]


class HeldOutSummary(BaseModel):
    share: float
    reviewed_images: int
    held_out_images: int
    image_ids: list[int]


class PolicyRead(BaseModel):
    project_id: int
    mode: str
    frozen: bool
    min_new_cells: int
    min_new_image_labels: int
    min_new_reviewed_images: int
    kinds: list[str]
    train_params: dict[str, dict[str, Any]]
    held_out_share: float
    auto_promote: bool
    promote_margin_f1_points: float
    last_trigger: dict[str, Any]
    updated_at: dt.datetime | None
    updated_by: int | None
    defaults: dict[str, Any]
    next_training: NextTraining
    held_out: HeldOutSummary
