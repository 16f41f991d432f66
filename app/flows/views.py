"""One Train: the plan before it starts, and the call that starts the chain."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body
from sqlalchemy.orm import Session

from app.auth.deps import AnnotatorAccess, ViewerAccess
from app.config import Settings
from app.deps import SessionDep, SettingsDep
from app.errors import ProblemError, problem_responses
from app.flows.recipe import plan_recipe, train_blocker
from app.flows.schemas import TrainRead
from app.jobs import inputs
from app.jobs import service as jobs
from app.jobs.kinds import JobKind
from app.jobs.params import TrainRecipeParams
from app.jobs.schemas import JobOut
from app.jobs.views import JOB_BODY_BYTES, QueueDep, job_problem
from app.retraining import service as retraining
from app.serving.service import serving

router = APIRouter(prefix="/projects/{project_id}/train", tags=["train"])


def recipe_inputs(session: Session, project_id: int, body: TrainRecipeParams) -> dict[str, Any]:
    """The chain's inputs: the body, with the policy's settings for the trainings it
    leaves out (the same settings automatic retraining uses)."""
    values = body.model_dump(mode="json", exclude_none=True)
    policy = retraining.get_policy(session, project_id)
    for step in ("seafeats", "seaclip"):
        if step not in body.model_fields_set and policy.train_params.get(step):
            values[step] = {**values[step], **policy.train_params[step]}
    return TrainRecipeParams.model_validate(values).model_dump(mode="json", exclude_none=True)


def _read(
    session: Session, project_id: int, settings: Settings, body: TrainRecipeParams
) -> TrainRead:
    """The plan for ``body`` (with the policy's settings), and the latest chain."""
    latest = jobs.list_jobs(session, project_id, kinds=[JobKind.train.value], limit=1)
    params = TrainRecipeParams.model_validate(recipe_inputs(session, project_id, body))
    return TrainRead(
        plan=plan_recipe(session, project_id, settings, params),
        job=JobOut.model_validate(latest[0]) if latest else None,
        serving=serving(session, project_id).describe(),
        blocked=train_blocker(session, project_id),
    )


@router.get("")
def train_plan(access: ViewerAccess, session: SessionDep, settings: SettingsDep) -> TrainRead:
    """What Train would run now (skipped steps say why), and the latest Train chain."""
    return _read(session, access.project.id, settings, TrainRecipeParams())


@router.post(
    "",
    status_code=202,
    responses=problem_responses(404, 409, 413, 422, 503),
    max_body_size=JOB_BODY_BYTES,
)
def train(
    access: AnnotatorAccess,
    session: SessionDep,
    settings: SettingsDep,
    queue: QueueDep,
    body: TrainRecipeParams = Body(default_factory=TrainRecipeParams),
) -> TrainRead:
    """Start the paper's recipe as one chain (409 names a Train already queued or
    running). Each step's parameters are optional: SeaFeats and SeaCLIP take the
    retraining policy's training settings, the rest their defaults (fit for a new
    project)."""
    blocked = train_blocker(session, access.project.id)
    if blocked is not None:
        raise ProblemError(422, f"{blocked.reason} {blocked.next_step}")
    try:
        chain = inputs.check_inputs(
            session, access.project, JobKind.train, recipe_inputs(session, access.project.id, body)
        )
        jobs.submit_job(
            session,
            queue,
            project_id=access.project.id,
            kind=JobKind.train.value,
            inputs=chain,
            user_id=access.user.id,
        )
    except jobs.JobError as exc:
        raise job_problem(exc) from None
    return _read(session, access.project.id, settings, body)
