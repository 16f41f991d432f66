"""Where a project stands, in counts: images a model can map (and those it cannot),
tagged images, models that answer, images they predicted, reviewed cells, and whether a
training is under way.

The browser's one next-step rule (``frontend/js/next-step.js``) reads these, so every
screen's prompt ("tag the 12 untagged photos", "press Train", "review the patch maps")
follows from the same facts. Counts, not lists: a survey may hold ten thousand photos.
"""

from __future__ import annotations

from pydantic import BaseModel
from sqlalchemy import distinct, func, select
from sqlalchemy.orm import Session

from app.images.models import Image
from app.jobs.kinds import TRAINING_JOB_KINDS
from app.jobs.models import Job, JobState
from app.labels.models import ImageLabel, PatchLabel
from app.predictions.models import Prediction
from app.serving.service import serving


class ProjectProgress(BaseModel):
    # Photos a model can map; those it cannot (too small, unreadable) are apart.
    images: int
    unmappable: int
    tagged: int
    # Models that answer for the project (what serves: one, or an ensemble's members).
    models: int
    # Images with a stored prediction of what serves.
    predicted: int
    # Cells a person reviewed (as the gallery's badges count them).
    reviewed_cells: int
    reviewed_images: int
    # A training (or a Train chain) is queued or running.
    training: bool


def project_progress(session: Session, project_id: int) -> ProjectProgress:
    in_project = (Image.project_id == project_id) & Image.unmappable.is_(None)
    images = session.scalar(select(func.count(Image.id)).where(in_project)) or 0
    unmappable = session.scalar(
        select(func.count(Image.id)).where(
            Image.project_id == project_id, Image.unmappable.is_not(None)
        )
    )
    tagged = session.scalar(
        select(func.count(ImageLabel.id))
        .join(Image, Image.id == ImageLabel.image_id)
        .where(in_project)
    )
    reviewed = (
        select(func.count(PatchLabel.id), func.count(distinct(PatchLabel.image_id)))
        .join(Image, Image.id == PatchLabel.image_id)
        .where(in_project)
    )
    cells, reviewed_images = session.execute(reviewed).one()
    answer = serving(session, project_id)
    shown = answer.version.id if answer.version is not None else None
    predicted: int | None = 0
    if shown is not None:
        predicted = session.scalar(
            select(func.count(Prediction.id))
            .join(Image, Image.id == Prediction.image_id)
            .where(in_project, Prediction.model_version_id == shown)
        )
    training = session.scalar(
        select(func.count(Job.id)).where(
            Job.project_id == project_id,
            Job.kind.in_(TRAINING_JOB_KINDS),
            Job.state.in_([JobState.queued.value, JobState.running.value]),
        )
    )
    return ProjectProgress(
        images=images,
        unmappable=unmappable or 0,
        tagged=tagged or 0,
        models=len(answer.members),
        predicted=predicted or 0,
        reviewed_cells=cells or 0,
        reviewed_images=reviewed_images or 0,
        training=bool(training),
    )
