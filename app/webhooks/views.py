"""Webhook endpoints, for project admins only: register, list, read with the delivery
log, resume a paused hook, rotate its secret, send a test delivery, delete."""

from __future__ import annotations

from fastapi import APIRouter, Query, Response

from app.auth.deps import AdminAccess
from app.deps import DbId, SessionDep, SettingsDep
from app.errors import problem_responses
from app.flows.notify import send_test
from app.jobs.views import QueueDep
from app.webhooks import service
from app.webhooks.schemas import DeliveryRead, WebhookCreate, WebhookCreated, WebhookRead

router = APIRouter(
    prefix="/projects/{project_id}/webhooks",
    tags=["webhooks"],
    responses=problem_responses(401, 403, 404, 422),
)


def _created(hook_read: WebhookRead, secret: str) -> WebhookCreated:
    return WebhookCreated(
        **hook_read.model_dump(), secret=secret, signature_header=service.SIGNATURE_HEADER
    )


@router.get("")
def list_webhooks(access: AdminAccess, session: SessionDep) -> list[WebhookRead]:
    return [WebhookRead.of(hook) for hook in service.list_hooks(session, access.project.id)]


@router.post("", status_code=201, responses=problem_responses(409))
def create_webhook(
    body: WebhookCreate, access: AdminAccess, session: SessionDep, settings: SettingsDep
) -> WebhookCreated:
    """Register a URL for events. The answer holds the signing secret: it is shown only
    now (rotate it to get a new one)."""
    hook = service.create_hook(
        session, access.project.id, body, access.user.id, settings.webhook_max_per_project
    )
    session.commit()
    return _created(WebhookRead.of(hook), hook.secret)


@router.get("/{hook_id}")
def get_webhook(hook_id: DbId, access: AdminAccess, session: SessionDep) -> WebhookRead:
    return WebhookRead.of(service.get_hook(session, access.project.id, hook_id))


@router.get("/{hook_id}/deliveries")
def list_deliveries(
    hook_id: DbId,
    access: AdminAccess,
    session: SessionDep,
    settings: SettingsDep,
    limit: int = Query(default=50, ge=1, le=1000),
) -> list[DeliveryRead]:
    """The hook's newest deliveries first (the log keeps SEAGRASS_WEBHOOK_DELIVERIES_KEPT)."""
    hook = service.get_hook(session, access.project.id, hook_id)
    shown = min(limit, settings.webhook_deliveries_kept)
    return [DeliveryRead.model_validate(d) for d in service.list_deliveries(session, hook, shown)]


@router.post("/{hook_id}/resume")
def resume_webhook(hook_id: DbId, access: AdminAccess, session: SessionDep) -> WebhookRead:
    """Deliver new events to a paused hook again (its failure count starts over)."""
    hook = service.resume_hook(session, service.get_hook(session, access.project.id, hook_id))
    session.commit()
    return WebhookRead.of(hook)


@router.post("/{hook_id}/rotate-secret")
def rotate_secret(hook_id: DbId, access: AdminAccess, session: SessionDep) -> WebhookCreated:
    """A new signing secret, shown only now; the old one stops signing at once."""
    hook = service.rotate_secret(session, service.get_hook(session, access.project.id, hook_id))
    session.commit()
    return _created(WebhookRead.of(hook), hook.secret)


@router.post("/{hook_id}/test", status_code=202, responses=problem_responses(409, 503))
def test_webhook(
    hook_id: DbId, access: AdminAccess, session: SessionDep, settings: SettingsDep, queue: QueueDep
) -> DeliveryRead:
    """Queue a ``ping`` delivery to this hook; its log shows how the receiver answered."""
    hook = service.get_hook(session, access.project.id, hook_id)
    return DeliveryRead.model_validate(send_test(session, hook, settings, queue))


@router.delete("/{hook_id}", status_code=204, response_class=Response)
def delete_webhook(hook_id: DbId, access: AdminAccess, session: SessionDep) -> Response:
    session.delete(service.get_hook(session, access.project.id, hook_id))
    session.commit()
    return Response(status_code=204)
