"""Retraining policy API: read it with when and why the next training starts, change it."""

from __future__ import annotations

from fastapi import APIRouter

from app.auth.deps import AdminAccess, ViewerAccess
from app.deps import SessionDep, SettingsDep
from app.errors import ProblemError, problem_responses
from app.flows.retrain_trigger import on_labels_changed
from app.jobs.views import QueueDep
from app.retraining import service
from app.retraining.schemas import PolicyRead, PolicyWrite

router = APIRouter(
    prefix="/projects/{project_id}/retraining-policy",
    tags=["retraining"],
    responses=problem_responses(401, 403, 404),
)


@router.get("")
def get_policy(access: ViewerAccess, session: SessionDep) -> PolicyRead:
    """The policy (defaults when never set), the held-out split, and ``next_training``:
    per model kind, the counts since its last training against the thresholds."""
    return service.policy_read(session, access.project)


@router.put("", responses=problem_responses(422))
def put_policy(
    body: PolicyWrite,
    access: AdminAccess,
    session: SessionDep,
    settings: SettingsDep,
    queue: QueueDep,
) -> PolicyRead:
    """Change the policy (fields left out keep their value); in auto mode the trigger
    is evaluated at once, so trainings already due start now."""
    try:
        service.update_policy(session, access.project, body, access.user.id)
    except service.PolicyError as exc:
        raise ProblemError(422, exc.detail) from None
    on_labels_changed(session, access.project, settings, access.user.id, queue)
    return service.policy_read(session, access.project)
