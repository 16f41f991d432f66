"""``GET /projects/{id}/progress``: where the project stands, in counts, for the next-step
prompts of every screen."""

from __future__ import annotations

from fastapi import APIRouter

from app.auth.deps import ViewerAccess
from app.deps import SessionDep
from app.flows.progress import ProjectProgress, project_progress

router = APIRouter(tags=["projects"])


@router.get("/projects/{project_id}/progress")
def progress(access: ViewerAccess, session: SessionDep) -> ProjectProgress:
    """Counts of images, tagged images, models that answer, images they predicted and
    reviewed cells, and whether a training is under way."""
    return project_progress(session, access.project.id)
