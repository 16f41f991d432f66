"""``GET /api/v1/projects/{project_id}/cover``: cover per survey level with intervals,
raw and corrected; and the difference between two surveys of a site."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query

from app.auth.deps import ViewerAccess
from app.cover import service
from app.cover.schemas import LEVELS, CoverReport, Level, SurveyDifference
from app.deps import SessionDep
from app.errors import problem_responses

router = APIRouter(
    prefix="/projects/{project_id}/cover",
    tags=["cover"],
    responses=problem_responses(401, 403, 404, 422),
)
DEFAULT_LEVELS = "project,survey,site,site_survey,transect"


@router.get(
    "",
    summary="Percent cover per class and group at each survey level, with 95 % intervals",
    description=(
        "Levels (comma-separated): " + ", ".join(LEVELS) + ". Every figure is mean percent "
        "cover with its standard error and 95 % bootstrap interval; `images` and `units` "
        "are the sample size; `raw` is cover as labelled (reviewed cells, else the model), "
        "`corrected` is corrected for the model's confusions estimated from reviewed cells."
    ),
)
def get_cover(
    access: ViewerAccess,
    session: SessionDep,
    levels: str = Query(DEFAULT_LEVELS, max_length=200, description="comma-separated levels"),
) -> CoverReport:
    wanted = [part.strip() for part in levels.split(",") if part.strip()]
    unknown = [part for part in wanted if part not in LEVELS]
    if unknown or not wanted:
        raise HTTPException(
            422, f"levels: unknown {', '.join(unknown) or '(none given)'}; use {', '.join(LEVELS)}"
        )
    chosen: list[Level] = [level for level in LEVELS if level in wanted]
    return service.cover_report(session, access.project, chosen)


@router.get(
    "/difference",
    summary="Change in cover at a site between two surveys, with its interval and test",
)
def get_difference(
    access: ViewerAccess,
    session: SessionDep,
    site: str = Query(min_length=1, max_length=200),
    first: str = Query(min_length=1, max_length=200, description="the earlier survey's name"),
    second: str = Query(min_length=1, max_length=200, description="the later survey's name"),
) -> SurveyDifference:
    return service.survey_difference(session, access.project, site, first, second)
