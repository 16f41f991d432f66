"""Review queue and pseudo-label confusion endpoints (viewers may read both)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Query

from app.auth.deps import ViewerAccess
from app.deps import SessionDep, StorageDep
from app.errors import problem_responses
from app.review import service
from app.review.schemas import PseudoLabelConfusion, ReviewQueue

router = APIRouter(tags=["review"], responses=problem_responses(401, 404, 422))


@router.get("/projects/{project_id}/review-queue")
def review_queue(
    access: ViewerAccess,
    session: SessionDep,
    limit: int = Query(20, ge=1, le=200),
    cursor: str | None = Query(None, max_length=200),
    by: Literal["entropy", "margin"] = Query("entropy", description="uncertainty measure"),
    cells: int = Query(service.TOP_CELLS, ge=1, le=100, description="top cells per image"),
) -> ReviewQueue:
    """Images to review first: label contradictions, then ensemble uncertainty and
    SeaFeats/SeaCLIP disagreement over unreviewed cells, with the top uncertain cells."""
    return ReviewQueue.model_validate(
        service.review_queue(
            session, access.project, limit=limit, cursor=cursor, measure=by, top_cells=cells
        )
    )


@router.get("/projects/{project_id}/pseudo-label-confusion", responses=problem_responses(409))
def pseudo_label_confusion(
    access: ViewerAccess,
    session: SessionDep,
    storage: StorageDep,
    job_id: int | None = Query(None, ge=1, le=2**31 - 1, description="default: the latest"),
) -> PseudoLabelConfusion:
    """CLIP pseudo-labels (columns) against human-reviewed cells (rows), so users see
    which prompts to fix."""
    return PseudoLabelConfusion.model_validate(
        service.pseudo_label_confusion(session, storage, access.project, job_id)
    )
