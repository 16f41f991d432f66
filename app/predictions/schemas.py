"""Prediction bodies."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict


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
    created_at: dt.datetime


class PredictionSummary(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    image_id: int
    model_version_id: int
    uncertainty: float
    margin: float
    created_at: dt.datetime
