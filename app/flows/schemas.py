"""Bodies of the Train endpoints."""

from __future__ import annotations

from pydantic import BaseModel

from app.flows.recipe import RecipePlan, TrainBlocked
from app.jobs.schemas import JobOut
from app.serving.schemas import ServingRead


class TrainRead(BaseModel):
    # What pressing Train does now, with the reason for each skipped step.
    plan: RecipePlan
    # The latest Train chain of the project (None when it never ran).
    job: JobOut | None
    serving: ServingRead
    # Why Train cannot start yet and what to do first; None when it can.
    blocked: TrainBlocked | None = None
