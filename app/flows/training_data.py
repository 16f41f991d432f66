"""What every job runner needs: the project's labelled images laid out as a training
folder, a scratch folder, progress reporting into the job, and earlier jobs' results."""

from __future__ import annotations

import hashlib
import json
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.images import mappable
from app.images.models import Image
from app.jobs.models import Job, JobKind, JobState
from app.jobs.runner import JobHandle
from app.jobs.service import JobCancelled
from app.labels.models import CLASSIFIED_CELL, ImageLabel, PatchLabel
from app.projects.models import Project
from app.storage import Storage, get_storage, scratch_root
from ml.datasets import class_folder_names
from ml.errors import SeagrassError, TrainingCancelled
from ml.labels import CellLabel, write_cell_labels
from ml.options import LEGACY_BACKBONE
from ml.training.progress import Progress


class JobInputError(SeagrassError):
    """A job's inputs do not fit the project's current data (fails the job clearly)."""


def storage(settings: Settings) -> Storage:
    return get_storage(settings)


Params = TypeVar("Params", bound=BaseModel)


def job_params(job: Job, model: type[Params]) -> Params:
    """The job's inputs as its parameter model (its defaults are the only defaults).

    Inputs were validated at submission; keys the model does not know (the batch API's
    bookkeeping) are left to their owners."""
    known = {k: v for k, v in (job.inputs or {}).items() if k in model.model_fields}
    try:
        return model.model_validate(known)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        raise JobInputError(f"params.{where}: {first.get('msg')}") from None


def project_of(session: Session, project_id: int) -> Project:
    project = session.get(Project, project_id)
    if project is None:
        raise JobInputError(f"project {project_id} no longer exists")
    return project


@dataclass
class TrainingFolder:
    """A project's labelled images laid out as ``root/<Class>/<image id>.<ext>``."""

    root: Path
    classes: list[str]
    keys: dict[int, str] = field(default_factory=dict)
    cells_csv: Path | None = None
    snapshot: dict[str, Any] = field(default_factory=dict)


_SAFE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"}


def _suffix(image: Image) -> str:
    suffix = Path(image.original_filename or "").suffix.lower()
    if suffix in _SAFE_SUFFIXES:
        return suffix
    return {"image/png": ".png", "image/tiff": ".tif", "image/webp": ".webp"}.get(
        image.mime, ".jpg"
    )


def build_training_folder(
    session: Session,
    store: Storage,
    project: Project,
    root: Path,
    image_ids: Sequence[int] | None = None,
    labelled_only: bool = True,
) -> TrainingFolder:
    """Link (or copy) the project's labelled images into a class-folder tree, write the
    reviewed cells as a cells CSV, and record a snapshot of exactly what went in."""

    classes = project.class_names
    folders = class_folder_names(classes)
    query = (
        select(Image, ImageLabel.label)
        .outerjoin(ImageLabel, ImageLabel.image_id == Image.id)
        .where(Image.project_id == project.id, mappable.MAPPABLE)
    )
    if image_ids is not None:
        query = query.where(Image.id.in_(list(image_ids)))
    rows = session.execute(query.order_by(Image.id)).all()
    result = TrainingFolder(root=root, classes=classes)
    images_snapshot = []
    root.mkdir(parents=True, exist_ok=True)
    for index, folder in enumerate(folders):
        (root / folder).mkdir(exist_ok=True)
        del index
    for image, label in rows:
        if label is None:
            if labelled_only:
                continue
            label = 0
        if not 0 <= label < len(classes):
            continue
        key = f"{folders[label]}/{image.id}{_suffix(image)}"
        target = root / key
        source = store.local_path(image.sha256)
        if source is not None:
            target.symlink_to(source)
        else:
            store.fetch_to(image.sha256, target)
        result.keys[image.id] = key
        images_snapshot.append([image.id, image.sha256, int(label)])
    if not result.keys:
        raise JobInputError("the project has no labelled images to train on; tag some images first")
    cells = session.execute(
        select(PatchLabel.image_id, PatchLabel.row, PatchLabel.col, PatchLabel.label)
        .where(PatchLabel.image_id.in_(list(result.keys)), CLASSIFIED_CELL)
        .order_by(PatchLabel.image_id, PatchLabel.row, PatchLabel.col)
    ).all()
    cell_rows = [
        CellLabel(result.keys[i], r, c, classes[lab])
        for i, r, c, lab in cells
        if 0 <= lab < len(classes) and r < project.grid_rows and c < project.grid_cols
    ]
    if cell_rows:
        result.cells_csv = write_cell_labels(root.parent / "reviewed_cells.csv", cell_rows)
    cells_snapshot = [[i, r, c, lab] for i, r, c, lab in cells]
    digest = hashlib.sha256(
        json.dumps({"images": images_snapshot, "cells": cells_snapshot}, sort_keys=True).encode()
    ).hexdigest()
    result.snapshot = {
        "images": images_snapshot,
        "cells": cells_snapshot,
        "num_images": len(images_snapshot),
        "num_reviewed_cells": len(cells_snapshot),
        "hash": digest,
    }
    return result


# Where a trainer's own progress ends in its job: storing and registering the result
# take a second or two, so a larger share would hold the last epochs' ETA too high.
TRAINER_END = 0.99


def training_progress(handle: JobHandle, low: float = 0.05, high: float = TRAINER_END) -> Any:
    """A trainer progress callback writing into the job; cancellation becomes
    ``TrainingCancelled`` so the trainer stops within one batch."""

    def callback(progress: Progress) -> None:
        message = progress.message or (
            f"epoch {progress.epoch + 1}/{progress.epochs}, step {progress.step}/{progress.steps}"
            + (f", loss {progress.loss:.4f}" if progress.loss is not None else "")
        )
        try:
            handle.report(low + (high - low) * progress.fraction, progress.stage, message)
        except JobCancelled:
            raise TrainingCancelled("cancelled by the user") from None

    return callback


def work_dir(settings: Settings) -> tempfile.TemporaryDirectory[str]:
    """This job's own scratch folder (see ``scratch_root``), removed when it ends."""
    base = scratch_root(settings)
    base.mkdir(parents=True, exist_ok=True)
    return tempfile.TemporaryDirectory(prefix="job-", dir=base)


def torch_threads(settings: Settings) -> int | None:
    threads = settings.worker_torch_threads
    return threads if threads > 0 else None


def latest_result(session: Session, project_id: int, kind: str, job_id: int | None = None) -> Job:
    query = select(Job).where(
        Job.project_id == project_id, Job.kind == kind, Job.state == JobState.succeeded.value
    )
    if job_id is not None:
        query = query.where(Job.id == job_id)
    job = session.scalars(query.order_by(Job.id.desc()).limit(1)).first()
    if job is None or not job.result:
        what = f"job {job_id}" if job_id is not None else f"a succeeded {kind} job"
        raise JobInputError(f"this job needs {what} in the project first")
    return job


def encoder_backbone(pretrain: Job) -> str:
    """The backbone a succeeded SimCLR job pretrained (older jobs: ResNet-18)."""
    return str((pretrain.result or {}).get("backbone", LEGACY_BACKBONE))


def latest_encoder(session: Session, project_id: int, backbone: str) -> Job | None:
    """The project's latest succeeded SimCLR job that pretrained ``backbone``."""
    query = select(Job).where(
        Job.project_id == project_id,
        Job.kind == JobKind.pretrain_simclr.value,
        Job.state == JobState.succeeded.value,
    )
    for job in session.scalars(query.order_by(Job.id.desc())):
        if job.result and encoder_backbone(job) == backbone:
            return job
    return None


def fetch_artefact(store: Storage, key: str, target: Path) -> Path:
    return store.fetch_to(key, target)
