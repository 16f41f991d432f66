"""What an import of photos triggers, once per import."""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.auth.models import User
from app.config import Settings
from app.flows.predicting import on_images_uploaded
from app.flows.retrain_trigger import on_labels_changed
from app.imports.service import ImportReport
from app.projects.models import Project


def after_import(
    session: Session, project: Project, user: User, report: ImportReport, settings: Settings
) -> None:
    """Prediction of the new images by what serves the project, and the retraining
    policy's check (folder labels count towards an automatic retraining). Neither fails
    the import."""
    stored = [f.image_id for f in report.files if f.status == "stored" and f.image_id]
    on_images_uploaded(session, project.id, stored, user.id, settings)
    if report.labelled:
        on_labels_changed(session, project, settings, user.id)
