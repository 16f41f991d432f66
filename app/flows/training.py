"""The training job runners: SimCLR pretraining, CLIP pseudo-labels, SeaFeats and SeaCLIP.

Each takes ``(session, job, handle)`` and its validated parameter model from
``app.jobs.params``, and returns the job's result JSON. Artefacts are written by the
trainers to a temporary file (they save atomically), then stored by content hash; the
ModelVersion row is added in the same transaction that marks the job succeeded, so a
version exists only once its file is complete, and a cancelled or failed job leaves none.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from app.flows.checkpoints import resumed_note, train_resuming, training_dir
from app.flows.training_data import (
    TRAINER_END,
    JobInputError,
    TrainingFolder,
    build_training_folder,
    fetch_artefact,
    job_params,
    latest_encoder,
    latest_result,
    project_of,
    storage,
    torch_threads,
    training_progress,
    work_dir,
)
from app.installation import service as installation
from app.jobs.models import Job, JobKind
from app.jobs.params import (
    PretrainParams,
    PseudoLabelParams,
    SeaClipParams,
    SeaFeatsParams,
)
from app.jobs.runner import JobHandle
from app.modelversions import service as registry
from app.modelversions.models import ModelKind, ModelStatus, ModelVersion
from app.projects.models import Project
from app.retraining.pseudo_cache import cached_pseudo_labels
from app.retraining.service import held_out_set, training_image_ids
from app.storage import Storage
from ml.bundle import ModelBundle, load_bundle
from ml.clip.loader import load_clip
from ml.clip.prompts import default_prompts, prompts_from_dict
from ml.clip.pseudo_label import summarise, to_cell_labels
from ml.datasets import class_folder_names
from ml.kinds import kind_of_job
from ml.labels import write_cell_labels
from ml.models import IMAGENET, has_packaged_imagenet
from ml.training.checkpoint import checkpoint_path_for
from ml.training.config import SeaClipConfig, SeaFeatsConfig, SimCLRConfig
from ml.training.seaclip import train_seaclip
from ml.training.seafeats import train_seafeats
from ml.training.simclr import train_simclr

# SimCLR's batch size and learning rate when the job leaves them out.
SIMCLR_BATCH_SIZE = 32
SIMCLR_LR = 1e-3


def run_pretrain_simclr(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    params = job_params(job, PretrainParams)
    project = project_of(session, job.project_id)
    store = storage(handle.settings)
    with training_dir(handle.settings, session, job) as tmp:
        handle.report(0.0, "preparing data", force=True)
        folder = build_training_folder(
            session,
            store,
            project,
            tmp / "data",
            params.image_ids,
            labelled_only=False,
        )
        session.commit()
        out = tmp / "encoder.pt"
        config = SimCLRConfig(
            backbone=params.backbone,
            epochs=params.epochs,
            batch_size=params.batch_size or SIMCLR_BATCH_SIZE,
            crop_size=params.crop_size,
            colour_jitter=params.colour_jitter,
            patch_size=params.patch_size,
            rows=project.grid_rows,
            cols=project.grid_cols,
            lr=params.lr or SIMCLR_LR,
            seed=params.seed,
        )
        payload = train_resuming(
            lambda resume: train_simclr(
                folder.root,
                out=out,
                config=config,
                progress=training_progress(handle),
                num_threads=torch_threads(handle.settings),
                resume=resume,
            ),
            checkpoint_path_for(out),
            handle,
        )
        resumed, note = resumed_note(payload["meta"].get("provenance"))
        handle.report(TRAINER_END, "storing encoder", note, force=True)
        key, size = registry.store_artefact(store, out)
    return {
        "resumed_after_epoch": resumed,
        "backbone": params.backbone,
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
    # Raises WeightsMissing (plain words, how to add them) before any work is done.
    model_name, pretrained = installation.clip_for_pseudo_labels(handle.settings)
    handle.report(low, "loading CLIP", force=True)
    clip = load_clip(model_name, pretrained)
    prompts = project_prompts(project, folder.classes, prompts_from_dict)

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
    key, size = registry.store_artefact(storage(handle.settings), out)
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
    params = job_params(job, PseudoLabelParams)
    project = project_of(session, job.project_id)
    with work_dir(handle.settings) as tmp:
        handle.report(0.0, "preparing data", force=True)
        folder = build_training_folder(
            session, storage(handle.settings), project, Path(tmp) / "data", params.image_ids
        )
        session.commit()
        return clip_pseudo_labels(
            project,
            folder,
            Path(tmp) / "pseudo_labels.csv",
            handle,
            0.05,
            0.95,
            params.batch_size,
        )


def project_prompts(project: Project, classes: Sequence[str], build: Any) -> Any:
    """The project's prompt groups as an ``ml.clip`` PromptSet: the ``background`` group
    is background, a group named like a class (e.g. ``fish`` -> Fish) is that outlier
    class, every other group is seagrass."""
    raw = project.prompts or {}
    if not raw:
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
    bundle = load_bundle(out)  # refuses a truncated or foreign file
    key, size = registry.store_artefact(store, out)
    # A fine-tuned version keeps its parent's network, whatever the job asked for.
    hyperparameters = {**hyperparameters, "backbone": bundle.meta.backbone}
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
    session: Session, store: Storage, job: Job, init: str, backbone: str, tmp: Path
) -> tuple[str, int | None, str]:
    """(the trainer's init: "random", "imagenet" or a file; parent version id; how) for
    an ``init`` parameter and the job's backbone."""
    kind = ModelKind(kind_of_job(job.kind).name)
    if init == "active":
        # Retraining after corrections continues from the model people corrected.
        current = registry.active_version_of_kind(session, job.project_id, kind.value)
        if current is None or current.file_key is None:
            why = f"no active {kind.value} model to fine-tune yet"
        elif (network := registry.version_backbone(current)) != backbone:
            why = f"the active {kind.value} model is a {network}, not {backbone}"
        else:
            return _init_from(session, store, job, f"model:{current.id}", backbone, tmp)
        start, parent, how = _init_from(session, store, job, "auto", backbone, tmp)
        return start, parent, f"{how}; {why}"
    if init == "auto":
        # ImageNet weights where the backbone ships them (measured best), else SeaFeats'
        # SimCLR encoder (the paper's recipe for a random start), else random.
        if has_packaged_imagenet(backbone):
            return IMAGENET, None, IMAGENET
        if kind == ModelKind.seaclip or latest_encoder(session, job.project_id, backbone) is None:
            return "random", None, f"random (no packaged ImageNet weights for {backbone})"
        init = "simclr"
    if init in ("random", IMAGENET):
        return init, None, init
    if init == "simclr":
        pretrain = latest_encoder(session, job.project_id, backbone)
        if pretrain is None:
            raise JobInputError(
                f"this job needs a succeeded pretrain_simclr job of backbone {backbone} in "
                "the project first"
            )
        path = fetch_artefact(store, str(pretrain.result["encoder_key"]), tmp / "encoder.pt")  # type: ignore[index]
        return str(path), None, f"simclr job {pretrain.id}"
    version_id = int(init.split(":", 1)[1])
    version = session.get(ModelVersion, version_id)
    if version is None or version.project_id != job.project_id or version.file_key is None:
        raise JobInputError(f"model version {version_id} not found in this project")
    path = fetch_artefact(store, version.file_key, tmp / "parent.pt")
    return str(path), version.id, f"model version {version.id}"


def _train_model(
    session: Session,
    job: Job,
    handle: JobHandle,
    kind: ModelKind,
    params: SeaFeatsParams | SeaClipParams,
) -> dict[str, Any]:
    """SeaFeats or SeaCLIP training on the project's tagged images (and reviewed cells)."""
    project = project_of(session, job.project_id)
    store = storage(handle.settings)
    with training_dir(handle.settings, session, job) as tmp:
        handle.report(0.0, "preparing data", force=True)
        # Held-out images stay out of every training.
        image_ids = training_image_ids(session, project, params.image_ids)
        folder = build_training_folder(session, store, project, tmp / "data", image_ids)
        # Said next to the count of images it trained on, so "6 of 8" is explained.
        folder.snapshot["set_aside_for_scoring"] = len(held_out_set(session, project.id))
        start, parent_id, init_how = _init_from(
            session, store, job, params.init, params.backbone, tmp
        )
        pseudo_job_id = None
        pseudo_csv = None
        inline_pseudo: dict[str, Any] | None = None
        if isinstance(params, SeaClipParams):
            try:
                pseudo = latest_result(
                    session, job.project_id, JobKind.pseudo_label.value, params.pseudo_label_job_id
                )
            except JobInputError:
                if params.pseudo_label_job_id is not None:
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
        # The job's settings as the trainer's config; what the job leaves out keeps the
        # library's default.
        settings: dict[str, Any] = {
            "init": start,
            "backbone": params.backbone,
            "epochs": params.epochs,
            "patch_size": params.patch_size,
            "seed": params.seed,
            "reviewed_weight": params.reviewed_weight,
            "rows": project.grid_rows,
            "cols": project.grid_cols,
            "classes": class_folder_names(folder.classes),
        }
        settings.update(
            {k: v for k, v in (("batch_size", params.batch_size), ("lr", params.lr)) if v}
        )
        run: dict[str, Any] = {
            "out": out,
            "resume": False,
            "cell_labels": folder.cells_csv,
            "progress": training_progress(handle, low),
            "num_threads": torch_threads(handle.settings),
        }
        hyper = params.model_dump(mode="json", exclude={"image_ids"}, exclude_none=True)
        hyper.update(init=init_how, rows=project.grid_rows, cols=project.grid_cols)
        # A registered version as init: its weights, or its encoder when the class list
        # changed since (the trainers' bundle init); the usual augmentation (bench/loop.py
        # measured fine-tuning this way).
        if isinstance(params, SeaFeatsParams):
            config = SeaFeatsConfig(
                threshold=params.threshold, freeze_encoder=params.freeze_encoder, **settings
            )

            def train(resume: bool) -> ModelBundle:
                return train_seafeats(folder.root, config=config, **{**run, "resume": resume})
        else:
            hyper["pseudo_label_job_id"] = pseudo_job_id
            if inline_pseudo is not None:
                hyper["pseudo_labels"] = {
                    k: inline_pseudo[k] for k in ("cells_key", "clip", "label_counts")
                }
            assert pseudo_csv is not None
            labels, clip_config = pseudo_csv, SeaClipConfig(**settings)

            def train(resume: bool) -> ModelBundle:
                return train_seaclip(
                    folder.root,
                    pseudo_labels=labels,
                    config=clip_config,
                    **{**run, "resume": resume},
                )

        bundle = train_resuming(train, checkpoint_path_for(out), handle)
        resumed, note = resumed_note(bundle.meta.provenance)
        handle.report(TRAINER_END, "registering model", note, force=True)
        version = _register(session, store, job, kind, out, folder, hyper, parent_id)
    return {
        "model_version_id": version.id,
        "kind": kind.value,
        "file_sha256": version.file_sha256,
        "resumed_after_epoch": resumed,
    }


def run_train_seafeats(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    return _train_model(session, job, handle, ModelKind.seafeats, job_params(job, SeaFeatsParams))


def run_train_seaclip(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    return _train_model(session, job, handle, ModelKind.seaclip, job_params(job, SeaClipParams))
