"""Sites and surveys of a project: listed, renamed, dated, and surveys made from the
images' capture dates."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response

from app.auth.deps import AnnotatorAccess, ViewerAccess
from app.deps import DbId, SessionDep
from app.errors import problem_responses
from app.images import survey_edits, surveys
from app.images.schemas import (
    SiteRead,
    SiteRename,
    SiteRenamed,
    SurveyCreate,
    SurveyRead,
    SurveysByDate,
    SurveysEdit,
    SurveysEdited,
    SurveyUpdate,
    Unplaced,
)

router = APIRouter(
    prefix="/projects/{project_id}",
    tags=["surveys"],
    responses=problem_responses(401, 403, 404, 422),
)


def _name(value: str, what: str) -> str:
    try:
        return surveys.clean_name(value, what)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None


@router.get("/sites", summary="The project's sites, with how many images each has")
def list_sites(access: ViewerAccess, session: SessionDep) -> list[SiteRead]:
    return surveys.list_sites(session, access.project.id)


@router.post("/sites/rename", summary="Rename a site (or merge it into another)")
def rename_site(body: SiteRename, access: AnnotatorAccess, session: SessionDep) -> SiteRenamed:
    new = _name(body.new_name, "new_name") if body.new_name is not None else None
    updated = surveys.rename_site(session, access.project.id, body.name, new)
    session.commit()
    return SiteRenamed(updated=updated)


@router.get("/surveys", summary="The project's surveys, dated ones by date")
def list_surveys(access: ViewerAccess, session: SessionDep) -> list[SurveyRead]:
    return surveys.list_surveys(session, access.project.id)


@router.patch(
    "/surveys",
    summary="Rename or date many surveys at once; all rows are saved, or none",
    description=(
        "Each row names a survey by `id`; `name` and `date` (ISO, 2026-03-14; null clears) "
        "left out stay as they are. A refused row (unknown survey: 404; empty or taken "
        "name, malformed date: 422) is reported in `errors` with its row, and nothing is saved."
    ),
)
def edit_surveys(body: SurveysEdit, access: AnnotatorAccess, session: SessionDep) -> SurveysEdited:
    updated = survey_edits.edit_surveys(session, access.project.id, body.surveys)
    session.commit()
    return SurveysEdited(updated=updated, surveys=surveys.list_surveys(session, access.project.id))


@router.get(
    "/surveys/unplaced",
    summary="How many images have no site, no survey or no transect",
)
def unplaced(access: ViewerAccess, session: SessionDep) -> Unplaced:
    return survey_edits.unplaced(session, access.project.id)


@router.post("/surveys", status_code=201, summary="Add a survey (a visit), dated or not")
def create_survey(body: SurveyCreate, access: AnnotatorAccess, session: SessionDep) -> SurveyRead:
    name = _name(body.name, "name")
    surveys.check_free(session, access.project.id, name, None)
    survey = surveys.survey_named(session, access.project.id, name, body.date)
    session.commit()
    return surveys.survey_read(survey, 0)


@router.patch("/surveys/{survey_id}", summary="Rename or date a survey")
def update_survey(
    survey_id: DbId, body: SurveyUpdate, access: AnnotatorAccess, session: SessionDep
) -> SurveyRead:
    survey = surveys.get_survey(session, access.project.id, survey_id)
    given = body.model_dump(exclude_unset=True)
    if "name" in given:
        if body.name is None:
            raise HTTPException(422, "name: a survey needs a name")
        name = _name(body.name, "name")
        surveys.check_free(session, access.project.id, name, survey.id)
        survey.name = name
    if "date" in given:
        survey.date = body.date
    session.commit()
    listed = {s.id: s for s in surveys.list_surveys(session, access.project.id)}
    return listed[survey.id]


@router.delete(
    "/surveys/{survey_id}",
    status_code=204,
    response_class=Response,
    summary="Delete a survey; its images stay, in no survey",
)
def delete_survey(survey_id: DbId, access: AnnotatorAccess, session: SessionDep) -> Response:
    survey = surveys.get_survey(session, access.project.id, survey_id)
    surveys.clear_survey(session, survey)
    session.commit()
    return Response(status_code=204)


@router.post(
    "/surveys/by-date",
    summary="Put images without a survey in the survey of the day they were taken",
)
def surveys_by_date(access: AnnotatorAccess, session: SessionDep) -> SurveysByDate:
    moved, made = surveys.images_by_date(session, access.project.id)
    session.commit()
    listed = {s.id: s for s in surveys.list_surveys(session, access.project.id)}
    return SurveysByDate(moved=moved, surveys=[listed[s.id] for s in made])
