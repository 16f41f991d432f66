"""The model registry: reads and writes of model versions (register, promote, roll
back, build an ensemble, delete). Nothing here trains, predicts or queues work: the
job runners and what follows a training live in ``app.flows``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.modelversions.models import ModelKind, ModelStatus, ModelVersion
from app.predictions.models import Prediction
from app.serving import predictors
from app.storage import Storage
from ml.errors import SeagrassError
from ml.options import LEGACY_BACKBONE


class RegistryError(SeagrassError):
    """A registry request that cannot be done; ``status`` is the HTTP status."""

    status = 409

    def __init__(self, detail: str, status: int = 409) -> None:
        super().__init__(detail)
        self.detail = detail
        self.status = status


# ------------------------------------------------------------------ registry reads


def get_version(session: Session, project_id: int, version_id: int) -> ModelVersion:
    version = session.get(ModelVersion, version_id)
    if version is None or version.project_id != project_id:
        raise RegistryError(f"model version {version_id} not found", status=404)
    return version


def list_versions(
    session: Session, project_id: int, kind: str | None = None, status: str | None = None
) -> list[ModelVersion]:
    query = select(ModelVersion).where(ModelVersion.project_id == project_id)
    if kind:
        query = query.where(ModelVersion.kind == kind)
    if status:
        query = query.where(ModelVersion.status == status)
    return list(session.scalars(query.order_by(ModelVersion.id.desc())))


def active_version_of_kind(session: Session, project_id: int, kind: str) -> ModelVersion | None:
    """The project's active version of ``kind`` (promoting one retires the other)."""
    return session.scalars(
        select(ModelVersion)
        .where(
            ModelVersion.project_id == project_id,
            ModelVersion.kind == kind,
            ModelVersion.status == ModelStatus.active.value,
        )
        .order_by(ModelVersion.id.desc())
        .limit(1)
    ).first()


def version_backbone(version: ModelVersion) -> str:
    """The backbone a registered version was trained with (older ones: ResNet-18)."""
    return str((version.hyperparameters or {}).get("backbone", LEGACY_BACKBONE))


# ------------------------------------------------------------------ registry writes


def promote(session: Session, version: ModelVersion, user_id: int | None) -> ModelVersion:
    """Make ``version`` the active one of its kind; the previous active one is retired.

    Promoting a single model also retires an active ensemble it is not part of, so the
    promoted model is what answers (an active ensemble would otherwise win)."""
    if version.status == ModelStatus.active.value:
        return version
    now = utcnow()
    for other in session.scalars(
        select(ModelVersion).where(
            ModelVersion.project_id == version.project_id,
            ModelVersion.status == ModelStatus.active.value,
        )
    ):
        outvoted = other.kind == ModelKind.ensemble.value and version.id not in (
            other.components or []
        )
        if other.kind == version.kind or outvoted:
            other.status = ModelStatus.retired.value
    version.status = ModelStatus.active.value
    version.promoted_by = user_id
    version.promoted_at = now
    session.commit()
    return version


def rollback(session: Session, project_id: int, kind: str, user_id: int | None) -> ModelVersion:
    """Retire the active version of ``kind`` and reactivate the one active before it."""
    current = session.scalars(
        select(ModelVersion).where(
            ModelVersion.project_id == project_id,
            ModelVersion.kind == kind,
            ModelVersion.status == ModelStatus.active.value,
        )
    ).first()
    if current is None:
        raise RegistryError(f"no active {kind} model to roll back from")
    previous = session.scalars(
        select(ModelVersion)
        .where(
            ModelVersion.project_id == project_id,
            ModelVersion.kind == kind,
            ModelVersion.status == ModelStatus.retired.value,
            ModelVersion.promoted_at.is_not(None),
            ModelVersion.id != current.id,
        )
        .order_by(ModelVersion.promoted_at.desc(), ModelVersion.id.desc())
        .limit(1)
    ).first()
    if previous is None:
        raise RegistryError(f"no earlier promoted {kind} version to roll back to")
    current.status = ModelStatus.retired.value
    previous.status = ModelStatus.active.value
    previous.promoted_by = user_id
    previous.promoted_at = utcnow()
    session.commit()
    return previous


def create_ensemble(
    session: Session, project_id: int, component_ids: Sequence[int], user_id: int | None
) -> ModelVersion:
    """An ensemble version over existing SeaFeats/SeaCLIP versions (no file of its own)."""
    ids = list(dict.fromkeys(component_ids))
    if len(ids) < 2:
        raise RegistryError("an ensemble needs at least two different model versions", status=422)
    members = [get_version(session, project_id, i) for i in ids]
    for member in members:
        if member.kind == ModelKind.ensemble.value:
            raise RegistryError(f"version {member.id} is an ensemble; use its members", status=422)
    if len({tuple(m.classes) for m in members}) > 1:
        raise RegistryError("the members have different class lists", status=422)
    version = ModelVersion(
        project_id=project_id,
        kind=ModelKind.ensemble.value,
        components=ids,
        classes=list(members[0].classes),
        hyperparameters={"components": ids, "method": "standardised-logit mean"},
        training_set={"components": ids},
        created_by=user_id,
        status=ModelStatus.candidate.value,
    )
    session.add(version)
    session.commit()
    return version


def delete_version(session: Session, store: Storage, version: ModelVersion) -> None:
    """Delete a version and its predictions; its file goes only when no other version
    (of any project) still names it, and then its loaded models leave this process's
    predictor caches."""
    if version.status == ModelStatus.active.value:
        raise RegistryError(
            f"model version {version.id} is active; promote or roll back to another first"
        )
    users = [
        v.id
        for v in session.scalars(
            select(ModelVersion).where(
                ModelVersion.project_id == version.project_id,
                ModelVersion.kind == ModelKind.ensemble.value,
            )
        )
        if version.id in (v.components or [])
    ]
    if users:
        raise RegistryError(
            f"model version {version.id} is part of ensemble version(s) {users}; delete those first"
        )
    key, sha256 = version.file_key, version.file_sha256
    session.execute(delete(Prediction).where(Prediction.model_version_id == version.id))
    for child in session.scalars(select(ModelVersion).where(ModelVersion.parent_id == version.id)):
        child.parent_id = None
    session.delete(version)
    session.flush()
    still_used = (
        key is not None
        and session.scalar(select(func.count(ModelVersion.id)).where(ModelVersion.file_key == key))
    ) or 0
    session.commit()
    if key is not None and not still_used:
        store.delete(key)
        predictors.evict(c for c in (key, sha256) if c)


def store_artefact(store: Storage, path: Path) -> tuple[str, int]:
    """Copy a finished artefact into the store; returns (key = sha256, size)."""
    with path.open("rb") as handle:
        stored = store.put_stream(handle)
    return stored.key, stored.size
