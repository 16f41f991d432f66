"""Review queue and pseudo-label confusion endpoints (viewers may read both)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query
from sqlalchemy.orm import Session

from app.auth.deps import ProjectAccess, viewer
from app.db import get_session
from app.deps import get_storage_dep
from app.errors import problem_responses
from app.review import service
from app.review.schemas import PseudoLabelConfusion, ReviewQueue
from app.storage import Storage

router = APIRouter(tags=["review"], responses=problem_responses(401, 404, 422))


@router.get("/projects/{project_id}/review-queue", response_model=ReviewQueue)
def review_queue(
    limit: int = Query(20, ge=1, le=200),
    cursor: str | None = Query(None, max_length=200),
    by: Literal["entropy", "margin"] = Query("entropy", description="uncertainty measure"),
    cells: int = Query(service.TOP_CELLS, ge=1, le=100, description="top cells per image"),
    access: ProjectAccess = Depends(viewer),
    session: Session = Depends(get_session),
) -> ReviewQueue:
    """Images to review first: label contradictions, then ensemble uncertainty and
    SeaFeats/SeaCLIP disagreement over unreviewed cells, with the top uncertain cells."""
    return ReviewQueue.model_validate(
        service.review_queue(
            session, access.project, limit=limit, cursor=cursor, measure=by, top_cells=cells
        )
    )


@router.get(
    "/projects/{project_id}/pseudo-label-confusion",
    response_model=PseudoLabelConfusion,
    responses=problem_responses(409),
)
def pseudo_label_confusion(
    job_id: int | None = Query(None, ge=1, le=2**31 - 1, description="default: the latest"),
    access: ProjectAccess = Depends(viewer),
    session: Session = Depends(get_session),
    storage: Storage = Depends(get_storage_dep),
) -> PseudoLabelConfusion:
    """CLIP pseudo-labels (columns) against human-reviewed cells (rows), so users see
    which prompts to fix."""
    return PseudoLabelConfusion.model_validate(
        service.pseudo_label_confusion(session, storage, access.project, job_id)
    )
