"""``GET /api/v1/capabilities``: what this installation can run, for the UI and scripts;
``GET /api/v1/model-kinds``: the model kinds it knows, with their names for people."""

from __future__ import annotations

from fastapi import APIRouter

from app.auth.deps import CurrentUser
from app.auth.models import User
from app.deps import SessionDep, SettingsDep
from app.installation import service
from app.installation.schemas import (
    CapabilitiesRead,
    ModelKindRead,
    QueueRead,
    WeightStatusRead,
    WorkerRead,
)
from app.queue import is_embedded
from ml.kinds import MODEL_KINDS_REGISTRY

router = APIRouter(tags=["installation"])


def _weights(status: service.WeightStatus, user: User) -> WeightStatusRead:
    path = str(status.path) if status.path is not None and user.is_admin else None
    return WeightStatusRead(
        available=status.available,
        name=status.name,
        path=path,
        reason=status.reason,
        how_to_add=status.how_to_add,
    )


@router.get("/capabilities")
def capabilities(user: CurrentUser, session: SessionDep, settings: SettingsDep) -> CapabilitiesRead:
    queues = {
        name: QueueRead(
            live=bool(workers),
            workers=[
                WorkerRead(name=w.worker_id, device=w.device, seen_at=w.seen_at) for w in workers
            ],
        )
        for name, workers in service.by_queue(service.live_workers(session, settings)).items()
    }
    return CapabilitiesRead(
        clip=_weights(service.clip_weights(settings), user),
        imagenet_resnet18=_weights(service.imagenet_resnet18(settings), user),
        device=service.describe_device(),
        broker="embedded" if is_embedded(settings) else "redis",
        queues=queues,
        map_tile_url=settings.map_tile_url,
    )


@router.get("/model-kinds")
def model_kinds(user: CurrentUser) -> list[ModelKindRead]:
    """The ``ml.kinds`` registry in its order, so the UI names kinds as the library does."""
    return [
        ModelKindRead(
            name=spec.name,
            title=spec.title,
            artefact=spec.artefact,
            description=spec.description,
            job_kind=spec.job_kind,
            ensemble_member=spec.ensemble_member,
        )
        for spec in MODEL_KINDS_REGISTRY.values()
    ]
