"""Response bodies of the review endpoints."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class Reason(BaseModel):
    code: str = Field(description="for_scoring | contradicts_label | models_disagree | uncertain")
    detail: str


class QueueCell(BaseModel):
    row: int
    col: int
    score: float
    entropy: float = Field(description="normalised entropy of the ensemble, 0..1")
    margin: float = Field(description="top-1 minus top-2 probability")
    label: str
    probs: list[float]
    labels_by_kind: dict[str, str]
    disagree: bool


class QueueItem(BaseModel):
    image_id: int
    for_scoring: bool = Field(
        description="set aside for scoring: its reviewed cells score new models and are "
        "never used to train"
    )
    filename: str
    label: int | None
    label_name: str | None
    score: float
    uncertainty: float
    margin: float
    disagreements: int
    reviewed_cells: int
    cells_total: int
    reasons: list[Reason]
    cells: list[QueueCell]


class ReviewQueue(BaseModel):
    items: list[QueueItem]
    next_cursor: str | None
    total: int
    for_scoring: int = Field(description="how many of the queued images are set aside for scoring")
    measure: str
    models: dict[str, int]
    classes: list[str]


class PseudoLabelConfusion(BaseModel):
    classes: list[str]
    pseudo_label_job_id: int | None
    source: dict[str, Any] | None = Field(
        default=None, description="{kind: pseudo_label_job | model_version, id}"
    )
    cells_compared: int
    matrix: list[list[int]] = Field(description="matrix[human][pseudo]")
    agreement: float | None
    per_class: dict[str, Any]
    rows: str
    columns: str
    note: str | None = None
