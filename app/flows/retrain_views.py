"""Where a project's retraining stands (``GET /projects/{id}/retraining-status``: what
the next review leads to, the one that runs, what became of the last), and the by-hand
start (``POST /projects/{id}/retrain``)."""

from __future__ import annotations

from fastapi import APIRouter

from app.auth.deps import AnnotatorAccess, ViewerAccess
from app.deps import SessionDep, SettingsDep
from app.errors import ProblemError, problem_responses
from app.flows.retrain_status import RetrainStatus, retrain_status
from app.flows.retrain_trigger import RetrainRefused, retrain_now
from app.jobs import service as jobs
from app.jobs.views import QueueDep, job_problem

router = APIRouter(prefix="/projects/{project_id}", tags=["retraining"])


@router.get("/retraining-status", responses=problem_responses(401, 403, 404))
def get_status(access: ViewerAccess, session: SessionDep) -> RetrainStatus:
    """What happens next ("3 more reviewed images start a retraining"), the retraining
    that runs (its corrections, progress and ETA), and the last one's outcome in words."""
    return retrain_status(session, access.project)


@router.post("/retrain", status_code=202, responses=problem_responses(401, 403, 404, 409, 503))
def post_retrain(
    access: AnnotatorAccess, session: SessionDep, settings: SettingsDep, queue: QueueDep
) -> RetrainStatus:
    """Retrain now, whatever the thresholds (409 while a training runs, naming it, or
    when there is no model to retrain yet)."""
    try:
        retrain_now(session, access.project, settings, queue, access.user.id)
    except jobs.JobError as exc:
        raise job_problem(exc) from None
    except RetrainRefused as exc:
        raise ProblemError(409, str(exc)) from None
    return retrain_status(session, access.project)
