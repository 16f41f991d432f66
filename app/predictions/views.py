"""Prediction reads (the workers write them)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query

from app.auth.deps import ViewerAccess
from app.deps import DbId, SessionDep
from app.errors import problem_responses
from app.images.models import Image
from app.predictions import service
from app.predictions.schemas import PredictionOut, PredictionSummary

router = APIRouter(prefix="/projects/{project_id}", tags=["predictions"])


@router.get("/images/{image_id}/predictions", responses=problem_responses(404))
def image_predictions(
    image_id: DbId,
    access: ViewerAccess,
    session: SessionDep,
) -> list[PredictionOut]:
    """Every prediction of one image, newest first, each naming its model version."""
    image = session.get(Image, image_id)
    if image is None or image.project_id != access.project.id:
        raise HTTPException(404, f"image {image_id} not found")
    return [PredictionOut.model_validate(p) for p in service.list_for_image(session, image_id)]


@router.get("/predictions")
def project_predictions(
    access: ViewerAccess,
    session: SessionDep,
    model_version_id: int | None = Query(default=None, ge=1, le=2**62),
    min_uncertainty: float | None = Query(default=None, ge=0, le=1),
    max_uncertainty: float | None = Query(default=None, ge=0, le=1),
    limit: int = Query(default=100, ge=1, le=1000),
    after: int | None = Query(default=None, ge=0, le=2**62),
) -> list[PredictionSummary]:
    """Prediction summaries of a project (keyset pages by id, ``after`` the last one)."""
    rows = service.list_for_project(
        session, access.project.id, model_version_id, min_uncertainty, max_uncertainty, limit, after
    )
    return [PredictionSummary.model_validate(p) for p in rows]
