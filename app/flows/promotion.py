"""Changes of what serves a project, by hand: promote, roll back, a new ensemble. Each
is a registry write followed by the one prediction refresh, so every screen follows."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy.orm import Session

from app.flows import notify
from app.flows.predicting import refresh_predictions
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion


def promote(session: Session, version: ModelVersion, user_id: int | None) -> ModelVersion:
    promoted = registry.promote(session, version, user_id)
    refresh_predictions(session, promoted.project_id, user_id)
    notify.model_promoted(session, promoted, "by hand", user_id)
    return promoted


def rollback(session: Session, project_id: int, kind: str, user_id: int | None) -> ModelVersion:
    restored = registry.rollback(session, project_id, kind, user_id)
    refresh_predictions(session, project_id, user_id)
    notify.model_promoted(session, restored, "rollback", user_id)
    return restored


def create_ensemble(
    session: Session, project_id: int, component_ids: Sequence[int], user_id: int | None
) -> ModelVersion:
    """A candidate ensemble; it serves once promoted (or when it is the pair that the
    active SeaFeats and SeaCLIP form), so predictions follow only then."""
    ensemble = registry.create_ensemble(session, project_id, component_ids, user_id)
    refresh_predictions(session, project_id, user_id)
    return ensemble
