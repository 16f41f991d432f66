"""The model registry (register, promote, roll back, delete) and the job functions that
produce what it holds: CLIP pseudo-labels, the SimCLR encoder, SeaFeats and SeaCLIP
models, and evaluations.

Job functions take ``(session, job, handle)`` and return the job's result JSON; the
worker's tasks only look them up by name. Artefacts are written by the trainers to a
temporary file (they save atomically), then stored by content hash; the ModelVersion
row is added in the same transaction that marks the job succeeded, so a version exists
only once its file is complete, and a cancelled or failed job leaves none.
"""

from __future__ import annotations

import hashlib
import json
import logging
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.config import get_settings
from app.db import utcnow
from app.images.models import Image
from app.jobs.models import Job, JobKind, JobState
from app.jobs.service import JobCancelled, JobHandle
from app.labels.models import ImageLabel, PatchLabel
from app.modelversions.models import ModelKind, ModelStatus, ModelVersion
from app.projects.models import Project
from app.storage import Storage, get_storage, scratch_root
from ml.errors import SeagrassError

log = logging.getLogger(__name__)


class RegistryError(SeagrassError):
    """A registry request that cannot be done; ``status`` is the HTTP status."""

    status = 409

    def __init__(self, detail: str, status: int = 409) -> None:
        super().__init__(detail)
        self.detail = detail
        self.status = status


class JobInputError(SeagrassError):
    """A job's inputs do not fit the project's current data (fails the job clearly)."""


def storage() -> Storage:
    return get_storage(get_settings())


def project_of(session: Session, project_id: int) -> Project:
    project = session.get(Project, project_id)
    if project is None:
        raise JobInputError(f"project {project_id} no longer exists")
    return project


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


def active_version(session: Session, project_id: int) -> ModelVersion | None:
    """The project's model for predictions: the most recently promoted active version."""
    return session.scalars(
        select(ModelVersion)
        .where(
            ModelVersion.project_id == project_id,
            ModelVersion.status == ModelStatus.active.value,
        )
        .order_by(ModelVersion.promoted_at.desc(), ModelVersion.id.desc())
        .limit(1)
    ).first()


def resolve_version(session: Session, project_id: int, version_id: int | None) -> ModelVersion:
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        if version is None or version.project_id != project_id:
            raise JobInputError(f"model version {version_id} not found in this project")
        return version
    version = active_version(session, project_id)
    if version is None:
        raise JobInputError(
            "the project has no active model: train one, then promote it "
            "(POST /api/v1/projects/{id}/models/{version}/promote)"
        )
    return version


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


# ------------------------------------------------------------------ registry writes


def promote(session: Session, version: ModelVersion, user_id: int | None) -> ModelVersion:
    """Make ``version`` the active one of its kind; the previous active one is retired."""
    if version.status == ModelStatus.active.value:
        return version
    now = utcnow()
    for other in session.scalars(
        select(ModelVersion).where(
            ModelVersion.project_id == version.project_id,
            ModelVersion.kind == version.kind,
            ModelVersion.status == ModelStatus.active.value,
        )
    ):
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
    (of any project) still names it."""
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
    from app.predictions.service import delete_for_version

    key = version.file_key
    delete_for_version(session, version.id)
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


def store_artefact(store: Storage, path: Path) -> tuple[str, int]:
    """Copy a finished artefact into the store; returns (key = sha256, size)."""
    with path.open("rb") as handle:
        stored = store.put_stream(handle)
    return stored.key, stored.size


# ------------------------------------------------------------------ predictor cache

_PREDICTORS: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
_PREDICTORS_LOCK = threading.Lock()


def predictor_for(session: Session, version: ModelVersion, rows: int, cols: int) -> Any:
    """A loaded ``ml.predict.Predictor`` for a version, reused across jobs in a worker."""
    from ml.bundle import load_bundle
    from ml.predict import Predictor

    members = (
        [session.get(ModelVersion, i) for i in version.components]
        if version.kind == ModelKind.ensemble.value
        else [version]
    )
    keys = []
    for member in members:
        if member is None or member.file_key is None:
            raise JobInputError(f"model version {version.id} has a missing member or file")
        keys.append(member.file_key)
    cache_key = (tuple(keys), rows, cols)
    with _PREDICTORS_LOCK:
        if cache_key in _PREDICTORS:
            _PREDICTORS.move_to_end(cache_key)
            return _PREDICTORS[cache_key]
    store = storage()
    bundles = []
    for key in keys:
        with store.materialise(key) as path:
            bundles.append(load_bundle(path))
    predictor = Predictor(bundles, rows=rows, cols=cols)
    with _PREDICTORS_LOCK:
        _PREDICTORS[cache_key] = predictor
        while len(_PREDICTORS) > 2:
            _PREDICTORS.popitem(last=False)
    return predictor


# ------------------------------------------------------------------ training data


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


def class_folder_names(classes: Sequence[str]) -> list[str]:
    """Folder names for class names: the names themselves when they are safe path parts."""
    names = []
    for index, name in enumerate(classes):
        safe = "".join(ch if ch.isalnum() or ch in "-_ " else "_" for ch in name).strip()
        names.append(safe if safe and safe not in names else f"class_{index}")
    return names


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
    from ml.labels import CellLabel, write_cell_labels

    classes = project.class_names
    folders = class_folder_names(classes)
    query = (
        select(Image, ImageLabel.label)
        .outerjoin(ImageLabel, ImageLabel.image_id == Image.id)
        .where(Image.project_id == project.id)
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
        .where(PatchLabel.image_id.in_(list(result.keys)))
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


def training_progress(handle: JobHandle, low: float = 0.05, high: float = 0.95) -> Any:
    """A trainer progress callback writing into the job; cancellation becomes
    ``TrainingCancelled`` so the trainer stops within one batch."""
    from ml.training.common import Progress, TrainingCancelled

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


def work_dir() -> tempfile.TemporaryDirectory[str]:
    """A scratch folder of this process's own (see app.storage.scratch_root), removed
    when the job ends."""
    base = scratch_root(get_settings())
    base.mkdir(parents=True, exist_ok=True)
    return tempfile.TemporaryDirectory(prefix="job-", dir=base)


def torch_threads() -> int | None:
    from app.queue import get_queue_settings

    threads = get_queue_settings().worker_torch_threads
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


def fetch_artefact(store: Storage, key: str, target: Path) -> Path:
    return store.fetch_to(key, target)


# ------------------------------------------------------------------ job functions


def run_pretrain_simclr(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    from ml.training.simclr import train_simclr

    params = job.inputs or {}
    project = project_of(session, job.project_id)
    store = storage()
    with work_dir() as tmp:
        handle.report(0.0, "preparing data", force=True)
        folder = build_training_folder(
            session,
            store,
            project,
            Path(tmp) / "data",
            params.get("image_ids"),
            labelled_only=False,
        )
        session.commit()
        out = Path(tmp) / "encoder.pt"
        train_simclr(
            folder.root,
            out=out,
            epochs=int(params.get("epochs", 10)),
            batch_size=int(params.get("batch_size") or 32),
            crop_size=params.get("crop_size"),
            patch_size=int(params.get("patch_size", 64)),
            rows=project.grid_rows,
            cols=project.grid_cols,
            lr=float(params.get("lr") or 1e-3),
            seed=int(params.get("seed", 0)),
            progress=training_progress(handle),
            num_threads=torch_threads(),
        )
        handle.report(0.97, "storing encoder", force=True)
        key, size = store_artefact(store, out)
    return {
        "encoder_key": key,
        "sha256": key,
        "size": size,
        "training_set": {k: folder.snapshot[k] for k in ("num_images", "hash")},
    }


def clip_pseudo_labels(
    project: Project,
    folder: TrainingFolder,
    out: Path,
    handle: JobHandle,
    low: float,
    high: float,
    batch_size: int = 64,
) -> dict[str, Any]:
    """Zero-shot CLIP labels for every cell of the folder's images, written to ``out``
    (a cells CSV with ``prob_<group>`` columns) and stored; returns the summary."""
    from app.config import get_settings
    from app.installation.service import clip_for_pseudo_labels
    from ml.clip.loader import load_clip
    from ml.clip.prompts import prompts_from_dict
    from ml.clip.pseudo_label import summarise, to_cell_labels
    from ml.labels import write_cell_labels

    clip_model, clip_pretrained = clip_for_pseudo_labels(get_settings())
    handle.report(low, "loading CLIP", force=True)
    clip = load_clip(clip_model, clip_pretrained)
    prompts = project_prompts(project, folder.classes, prompts_from_dict)
    from app.retraining.pseudo_cache import cached_pseudo_labels  # CLIP once per image

    images = [
        (folder.keys[i], sha, folder.keys[i].split("/")[0])
        for i, sha, _ in folder.snapshot["images"]
    ]
    labels, reuse = cached_pseudo_labels(
        handle.factory,
        folder.root,
        images,
        clip=clip,
        prompts=prompts,
        rows=project.grid_rows,
        cols=project.grid_cols,
        classes=folder.classes,
        batch_size=batch_size,
        progress=training_progress(handle, low + 0.02, high),
    )
    write_cell_labels(out, to_cell_labels(labels, prompts))
    key, size = store_artefact(storage(), out)
    return {
        "cells_key": key,
        "size": size,
        "cells": len(labels),
        "label_counts": summarise(labels),
        "images_cached": reuse,
        "clip": clip.identity,
        "training_set": {k: folder.snapshot[k] for k in ("num_images", "hash")},
    }


def run_pseudo_label(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    params = job.inputs or {}
    project = project_of(session, job.project_id)
    with work_dir() as tmp:
        handle.report(0.0, "preparing data", force=True)
        folder = build_training_folder(
            session, storage(), project, Path(tmp) / "data", params.get("image_ids")
        )
        session.commit()
        return clip_pseudo_labels(
            project,
            folder,
            Path(tmp) / "pseudo_labels.csv",
            handle,
            0.05,
            0.95,
            int(params.get("batch_size", 64)),
        )


def project_prompts(project: Project, classes: Sequence[str], build: Any) -> Any:
    """The project's prompt groups as an ``ml.clip`` PromptSet: the ``background`` group
    is background, a group named like a class (e.g. ``fish`` -> Fish) is that outlier
    class, every other group is seagrass."""
    raw = project.prompts or {}
    if not raw:
        from ml.clip.prompts import default_prompts

        return default_prompts(classes)
    if "groups" in raw:  # already in ml.clip's own layout
        return build(raw, "project prompts")
    by_lower = {c.lower(): c for c in classes}
    groups = {str(name): list(items) for name, items in raw.items()}
    background = [g for g in groups if g.lower() == "background"] or [next(iter(groups))]
    outliers = {
        g: by_lower[g.lower()]
        for g in groups
        if g not in background and g.lower() in by_lower and g.lower() != "seagrass"
    }
    return build(
        {"groups": groups, "background": background, "outliers": outliers}, "project prompts"
    )


def _register(
    session: Session,
    store: Storage,
    job: Job,
    kind: ModelKind,
    out: Path,
    folder: TrainingFolder,
    hyperparameters: dict[str, Any],
    parent_id: int | None,
) -> ModelVersion:
    """Store a finished bundle and add its version row (committed with the job)."""
    from ml.bundle import load_bundle

    bundle = load_bundle(out)  # refuses a truncated or foreign file
    key, size = store_artefact(store, out)
    version = ModelVersion(
        project_id=job.project_id,
        kind=kind.value,
        parent_id=parent_id,
        training_set=folder.snapshot,
        hyperparameters=hyperparameters,
        metrics=dict(bundle.meta.metrics or {}),
        file_key=key,
        file_sha256=key,
        file_size=size,
        classes=list(bundle.meta.classes),
        status=ModelStatus.candidate.value,
        created_by=job.created_by,
        job_id=job.id,
    )
    session.add(version)
    session.flush()
    return version


def _init_from(
    session: Session, store: Storage, job: Job, init: str, tmp: Path
) -> tuple[str | None, int | None, str]:
    """(path of the init file, parent version id, how) for an ``init`` parameter."""
    if init == "active":
        # Retraining after corrections continues from the model people corrected.
        kind = ModelKind.seafeats if job.kind == JobKind.train_seafeats.value else ModelKind.seaclip
        current = active_version_of_kind(session, job.project_id, kind.value)
        if current is None or current.file_key is None:
            fallback = "auto" if kind == ModelKind.seafeats else "random"
            start, parent, how = _init_from(session, store, job, fallback, tmp)
            return start, parent, f"{how}; no active {kind.value} model to fine-tune yet"
        init = f"model:{current.id}"
    if init == "random":
        return None, None, "random"
    if init == "auto":
        # The project's SimCLR encoder when one was pretrained, else random init
        # (SeaFeats' template rule works from random init; SimCLR init is better).
        try:
            latest_result(session, job.project_id, JobKind.pretrain_simclr.value)
        except JobInputError:
            return None, None, "random (no SimCLR encoder in the project yet)"
        init = "simclr"
    if init == "simclr":
        pretrain = latest_result(session, job.project_id, JobKind.pretrain_simclr.value)
        path = fetch_artefact(store, str(pretrain.result["encoder_key"]), tmp / "encoder.pt")  # type: ignore[index]
        return str(path), None, f"simclr job {pretrain.id}"
    version_id = int(init.split(":", 1)[1])
    version = session.get(ModelVersion, version_id)
    if version is None or version.project_id != job.project_id or version.file_key is None:
        raise JobInputError(f"model version {version_id} not found in this project")
    path = fetch_artefact(store, version.file_key, tmp / "parent.pt")
    return str(path), version.id, f"model version {version.id}"


def _train_model(session: Session, job: Job, handle: JobHandle, kind: ModelKind) -> dict[str, Any]:
    """SeaFeats or SeaCLIP training on the project's tagged images (and reviewed cells)."""
    params = dict(job.inputs or {})
    project = project_of(session, job.project_id)
    store = storage()
    with work_dir() as tmp_name:
        tmp = Path(tmp_name)
        handle.report(0.0, "preparing data", force=True)
        from app.retraining.service import training_image_ids  # held-out images stay out

        image_ids = training_image_ids(session, project, params.get("image_ids"))
        folder = build_training_folder(session, store, project, tmp / "data", image_ids)
        init_path, parent_id, init_how = _init_from(
            session, store, job, str(params.get("init", "random")), tmp
        )
        pseudo_job_id = None
        pseudo_csv = None
        inline_pseudo: dict[str, Any] | None = None
        if kind == ModelKind.seaclip:
            try:
                pseudo = latest_result(
                    session,
                    job.project_id,
                    JobKind.pseudo_label.value,
                    params.get("pseudo_label_job_id"),
                )
            except JobInputError:
                if params.get("pseudo_label_job_id") is not None:
                    raise
                pseudo = None
            if pseudo is not None:
                pseudo_job_id = pseudo.id
                pseudo_csv = fetch_artefact(
                    store, str((pseudo.result or {})["cells_key"]), tmp / "pseudo.csv"
                )
        session.commit()  # no transaction stays open while training
        low = 0.05
        if kind == ModelKind.seaclip and pseudo_csv is None:
            # No pseudo-labels yet: make them first, within this job.
            pseudo_csv = tmp / "pseudo.csv"
            inline_pseudo = clip_pseudo_labels(project, folder, pseudo_csv, handle, 0.02, 0.3)
            low = 0.3
        out = tmp / "model.pt"
        common: dict[str, Any] = {
            "out": out,
            "epochs": int(params.get("epochs", 10)),
            "patch_size": int(params.get("patch_size", 64)),
            "seed": int(params.get("seed", 0)),
            "progress": training_progress(handle, low),
            "num_threads": torch_threads(),
            "rows": project.grid_rows,
            "cols": project.grid_cols,
            "classes": class_folder_names(folder.classes),
        }
        if params.get("batch_size"):
            common["batch_size"] = int(params["batch_size"])
        if params.get("reviewed_weight"):
            common["reviewed_weight"] = float(params["reviewed_weight"])
        if params.get("lr"):
            common["lr"] = float(params["lr"])
        if folder.cells_csv is not None:
            common["cell_labels"] = folder.cells_csv
        hyper = {k: v for k, v in params.items() if k != "image_ids"}
        hyper.update(init=init_how, rows=project.grid_rows, cols=project.grid_cols)
        # A registered version as init: its weights, or its encoder when the class list
        # changed since (the trainers' bundle init); the usual augmentation (bench/loop.py
        # measured fine-tuning this way).
        if kind == ModelKind.seafeats:
            from ml.training.seafeats import train_seafeats

            if params.get("threshold") is not None:
                common["threshold"] = float(params["threshold"])
            train_seafeats(folder.root, init=init_path or "random", **common)
        else:
            from ml.training.seaclip import train_seaclip

            hyper["pseudo_label_job_id"] = pseudo_job_id
            if inline_pseudo is not None:
                hyper["pseudo_labels"] = {
                    k: inline_pseudo[k] for k in ("cells_key", "clip", "label_counts")
                }
            assert pseudo_csv is not None
            train_seaclip(
                folder.root, pseudo_labels=pseudo_csv, init=init_path or "random", **common
            )
        handle.report(0.97, "registering model", force=True)
        version = _register(session, store, job, kind, out, folder, hyper, parent_id)
    return {"model_version_id": version.id, "kind": kind.value, "file_sha256": version.file_sha256}


def run_train_seafeats(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    return _train_model(session, job, handle, ModelKind.seafeats)


def run_train_seaclip(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    return _train_model(session, job, handle, ModelKind.seaclip)


def held_out_cells(
    session: Session, project_id: int, exclude_image_ids: set[int]
) -> dict[int, dict[tuple[int, int], int]]:
    """Reviewed cells of images not in a version's training set, by image."""
    cells: dict[int, dict[tuple[int, int], int]] = {}
    rows = session.execute(
        select(PatchLabel.image_id, PatchLabel.row, PatchLabel.col, PatchLabel.label)
        .join(Image, Image.id == PatchLabel.image_id)
        .where(Image.project_id == project_id)
    ).all()
    for image_id, row, col, label in rows:
        if image_id not in exclude_image_ids:
            cells.setdefault(image_id, {})[(row, col)] = label
    return cells


def patch_metrics(
    truth: Sequence[int], predicted: Sequence[int], classes: Sequence[str]
) -> dict[str, Any]:
    """Per-class precision/recall/F1, support-weighted F1, binary (background vs any
    seagrass) F1 and the confusion matrix."""
    import numpy as np

    n = len(classes)
    confusion = np.zeros((n, n), dtype=np.int64)
    for t, p in zip(truth, predicted, strict=True):
        confusion[t, p] += 1
    per_class: dict[str, dict[str, float]] = {}
    weighted = 0.0
    total = int(confusion.sum())
    for index, name in enumerate(classes):
        tp = float(confusion[index, index])
        precision = tp / confusion[:, index].sum() if confusion[:, index].sum() else 0.0
        recall = tp / confusion[index].sum() if confusion[index].sum() else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        support = int(confusion[index].sum())
        per_class[name] = {"precision": precision, "recall": recall, "f1": f1, "support": support}
        weighted += f1 * support
    truth_bin = np.asarray(truth) > 0
    pred_bin = np.asarray(predicted) > 0
    tp = float((truth_bin & pred_bin).sum())
    fp = float((~truth_bin & pred_bin).sum())
    fn = float((truth_bin & ~pred_bin).sum())
    binary = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) else 0.0
    return {
        "cells": total,
        "per_class": per_class,
        "f1_weighted": weighted / total if total else 0.0,
        "binary_f1": binary,
        "accuracy": float(np.trace(confusion)) / total if total else 0.0,
        "confusion": confusion.tolist(),
    }


def run_evaluate(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """Score a version on the project's reviewed cells of images it was not trained on."""
    params = job.inputs or {}
    version = resolve_version(session, job.project_id, params.get("model_version_id"))
    project = project_of(session, job.project_id)
    members = (
        [session.get(ModelVersion, i) for i in version.components]
        if version.kind == ModelKind.ensemble.value
        else [version]
    )
    trained_on: set[int] = set()
    for member in members:
        if member is not None:
            trained_on.update(int(row[0]) for row in (member.training_set or {}).get("images", []))
    cells = held_out_cells(session, job.project_id, trained_on)
    session.commit()
    summary: dict[str, Any] = {
        "held_out_images": len(cells),
        "held_out_cells": sum(len(c) for c in cells.values()),
        "evaluated_at": utcnow().isoformat(),
        "evaluate_job_id": job.id,
    }
    if not cells:
        summary["note"] = "no reviewed cells on images outside the training set; nothing to score"
        version.metrics = {**(version.metrics or {}), "held_out": summary}
        return {"model_version_id": version.id, "metrics": summary}
    handle.report(0.0, "loading model", force=True)
    predictor = predictor_for(session, version, project.grid_rows, project.grid_cols)
    store = storage()
    truth: list[int] = []
    predicted: list[int] = []
    images = list(session.scalars(select(Image).where(Image.id.in_(list(cells)))))
    for done, image in enumerate(images, start=1):
        handle.check_cancel()
        grid = predictor.predict(store.read_bytes(image.sha256), name=str(image.id)).grid_labels()
        for (row, col), label in cells[image.id].items():
            if row < grid.shape[0] and col < grid.shape[1]:
                truth.append(int(label))
                predicted.append(int(grid[row, col]))
        handle.report(done / len(images), "evaluating", f"{done}/{len(images)} images")
    summary.update(patch_metrics(truth, predicted, project.class_names))
    version = session.get(ModelVersion, version.id, populate_existing=True) or version
    version.metrics = {**(version.metrics or {}), "held_out": summary}
    return {"model_version_id": version.id, "metrics": summary}


def run_export(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """Render one export format into the store; the job result names the file."""
    from app.exports import service as exports
    from app.exports.formats import EXPORTS

    params = job.inputs or {}
    name = str(params.get("format", ""))
    if name not in EXPORTS:
        raise JobInputError(f"unknown export format {name!r}; expected one of {', '.join(EXPORTS)}")
    fmt = EXPORTS[name]
    project = exports.export_project(project_of(session, job.project_id))
    store = storage()
    handle.report(0.0, "exporting", force=True)
    pending: list[str] = []
    size = 0
    with store.open_writer() as writer:
        for piece in fmt.render(project, exports.iter_records(session, project)):
            pending.append(piece)
            size += len(piece)
            if size >= 1 << 16:
                writer.write("".join(pending).encode())
                pending, size = [], 0
                handle.check_cancel()
        if pending:
            writer.write("".join(pending).encode())
        stored = writer.commit()
    session.commit()
    return {
        "file_key": stored.key,
        "size": stored.size,
        "format": name,
        "filename": f"project-{project.id}-{fmt.filename}",
        "media_type": fmt.media_type,
    }


def after_training(factory: Any, job_id: int, queue: Any = None) -> int | None:
    """After a training job succeeded: a project's first model becomes active, so the
    project is useful on day one, and predictions for all its images are queued (the id
    of that predict job is returned). Later versions stay candidates until promoted.
    Off with ``SEAGRASS_AUTO_PROMOTE_FIRST_MODEL=false``."""
    from app.predictions.service import queue_predictions
    from app.queue import get_queue_settings

    if not get_queue_settings().auto_promote_first_model:
        return None
    with factory() as session:
        job = session.get(Job, job_id)
        if (
            job is None
            or job.state != JobState.succeeded.value
            or job.kind not in (JobKind.train_seafeats.value, JobKind.train_seaclip.value)
        ):
            return None
        version = session.get(ModelVersion, (job.result or {}).get("model_version_id"))
        if version is None or active_version(session, job.project_id) is not None:
            return None
        version.note = "promoted automatically: the project's first model"
        promote(session, version, None)
        predict_id = queue_predictions(session, version, job.created_by, queue=queue)
        if predict_id is None:
            return None
        job.result = {**(job.result or {}), "auto_promoted": True, "predict_job_id": predict_id}
        session.commit()
        return predict_id
