"""Retraining policy, the held-out split, the automatic trigger and model choice.

* The policy (manual or auto, thresholds, freeze) is a row per project; a project
  without one uses the defaults.
* The held-out split ("set aside for scoring") is a share of the project's images,
  chosen by hashing (project id, image sha256), and at least ``MIN_HELD_OUT_IMAGES``
  of them (the lowest-hashed) in a project of four times as many. It is known before
  any review, so the review queue can show those images early; only their reviewed
  cells score. Held-out images are left out of every training (``training_image_ids``);
  scoring also skips any a compared model was trained on (an image can join the set
  when the project grows past a minimum's step or another image is deleted).
* ``next_training`` says which trainings the thresholds make due; the trigger that
  enqueues them after label writes is ``app.flows.retrain_trigger``.
* ``score_predictions`` gives the held-out scores that ``app.flows.after_training``
  compares (its promotion rule is ``app.flows.promotion.decide_promotion``).
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import ValidationError
from sqlalchemy import distinct, func, select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.images.models import Image
from app.jobs.kinds import JOB_KINDS, TRAINING_JOB_KINDS
from app.jobs.models import Job, JobState
from app.labels.models import CLASSIFIED_CELL, LabelEvent, PatchLabel
from app.projects.models import Project
from app.retraining.models import (
    DEFAULT_HELD_OUT_SHARE,
    DEFAULT_KINDS,
    DEFAULT_MIN_NEW_CELLS,
    DEFAULT_MIN_NEW_IMAGE_LABELS,
    DEFAULT_MIN_NEW_REVIEWED_IMAGES,
    DEFAULT_PROMOTE_MARGIN_F1_POINTS,
    MIN_HELD_OUT_IMAGES,
    RetrainingMode,
    RetrainingPolicy,
)
from app.retraining.schemas import (
    HeldOutSummary,
    KindStatus,
    NextTraining,
    PolicyRead,
    PolicyWrite,
)
from ml.kinds import ENSEMBLE_MEMBERS, get_kind
from ml.metrics import classification_report, cover_error, percent_cover
from ml.options import SEAFEATS_FINETUNE_EPOCHS, SEAFEATS_FINETUNE_FREEZE_ENCODER

log = logging.getLogger(__name__)

TRAIN_KINDS = {name: str(get_kind(name).job_kind) for name in ENSEMBLE_MEMBERS}
# Job states that count as "a training happened (or is happening)" for the thresholds.
_COUNTED_STATES = (JobState.queued.value, JobState.running.value, JobState.succeeded.value)
_ACTIVE_STATES = (JobState.queued.value, JobState.running.value)

DEFAULTS: dict[str, Any] = {
    "mode": RetrainingMode.auto.value,
    "frozen": False,
    "min_new_cells": DEFAULT_MIN_NEW_CELLS,
    "min_new_image_labels": DEFAULT_MIN_NEW_IMAGE_LABELS,
    "min_new_reviewed_images": DEFAULT_MIN_NEW_REVIEWED_IMAGES,
    "kinds": list(DEFAULT_KINDS),
    "train_params": {},
    "held_out_share": DEFAULT_HELD_OUT_SHARE,
    "auto_promote": True,
    "promote_margin_f1_points": DEFAULT_PROMOTE_MARGIN_F1_POINTS,
}


# What a retraining that continues from the serving model uses where the policy's
# train_params say nothing: a short fine-tune (ml.options, measured with
# bench/finetune.py); a first Train and a training from scratch keep the job's schedule.
FINETUNE_PARAMS: dict[str, dict[str, Any]] = {
    "seafeats": {
        "epochs": SEAFEATS_FINETUNE_EPOCHS,
        "freeze_encoder": SEAFEATS_FINETUNE_FREEZE_ENCODER,
    }
}


class PolicyError(Exception):
    """A policy value that cannot be used; the API answers 422."""

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


# ------------------------------------------------------------------ policy


def get_policy(session: Session, project_id: int) -> RetrainingPolicy:
    """The project's policy; an unsaved row with the defaults when it has none."""
    policy = session.get(RetrainingPolicy, project_id)
    if policy is None:
        policy = RetrainingPolicy(project_id=project_id, last_trigger={}, updated_at=None)
        for key, value in DEFAULTS.items():
            setattr(policy, key, list(value) if isinstance(value, list) else value)
        policy.train_params = {}
    return policy


def check_train_params(params: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The policy's ``train_params`` checked against each kind's job parameters, keeping
    only the settings given: what is left out follows the defaults, including the
    retraining's own (``FINETUNE_PARAMS``) when they apply."""
    checked: dict[str, dict[str, Any]] = {}
    for kind, values in params.items():
        if "image_ids" in values:
            raise PolicyError(
                f"train_params.{kind}.image_ids: not allowed (trainings use every "
                "labelled image except the held-out ones)"
            )
        try:
            parsed = JOB_KINDS[TRAIN_KINDS[kind]].params.model_validate(values)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first.get("loc", ()))
            raise PolicyError(f"train_params.{kind}.{where}: {first.get('msg')}") from None
        checked[kind] = parsed.model_dump(
            mode="json", exclude_none=True, exclude_unset=True, exclude={"image_ids"}
        )
    return checked


def train_inputs(kind: str, values: dict[str, Any]) -> dict[str, Any]:
    """A ``kind`` training job's inputs for checked ``values``, every default filled in."""
    parsed = JOB_KINDS[TRAIN_KINDS[kind]].params.model_validate(values)
    return parsed.model_dump(mode="json", exclude_none=True, exclude={"image_ids"})


def update_policy(
    session: Session, project: Project, body: PolicyWrite, user_id: int | None
) -> RetrainingPolicy:
    policy = get_policy(session, project.id)
    values = body.model_dump(exclude_none=True)
    if "train_params" in values:
        values["train_params"] = check_train_params(values["train_params"])
    for key, value in values.items():
        setattr(policy, key, value)
    policy.updated_at = utcnow()
    policy.updated_by = user_id
    if session.get(RetrainingPolicy, project.id) is None:
        session.add(policy)
    session.commit()
    return policy


# ------------------------------------------------------------------ held-out split


def held_out_rank(project_id: int, sha256: str) -> float:
    """Where an image falls in [0, 1): fixed by the project and the image's content."""
    digest = hashlib.sha256(f"seagrass-held-out:{project_id}:{sha256}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def is_held_out(project_id: int, sha256: str, share: float) -> bool:
    """Whether the share alone sets the image aside (``held_out_set`` adds the minimum)."""
    return held_out_rank(project_id, sha256) < share


def held_out_minimum(images: int) -> int:
    """How many images are set aside for scoring at least, in a project of ``images``."""
    return min(MIN_HELD_OUT_IMAGES, images // 4)


def held_out_set(session: Session, project_id: int, share: float | None = None) -> set[int]:
    """Ids of the project's images set aside for scoring, reviewed or not: those whose
    rank falls under ``share``, topped up with the lowest-ranked to the minimum.
    A share of 0 holds nothing out."""
    if share is None:
        share = get_policy(session, project_id).held_out_share
    if share <= 0:
        return set()
    ranked = sorted(
        (held_out_rank(project_id, str(sha)), int(i))
        for i, sha in session.execute(
            select(Image.id, Image.sha256).where(Image.project_id == project_id)
        )
    )
    by_share = {i for rank, i in ranked if rank < share}
    return by_share | {i for _, i in ranked[: held_out_minimum(len(ranked))]}


def reviewed_images(session: Session, project_id: int) -> list[tuple[int, str]]:
    """(id, sha256) of the project's images with at least one reviewed cell."""
    reviewed = select(PatchLabel.image_id).distinct().subquery()
    return [
        (int(i), str(s))
        for i, s in session.execute(
            select(Image.id, Image.sha256)
            .join(reviewed, reviewed.c.image_id == Image.id)
            .where(Image.project_id == project_id)
            .order_by(Image.id)
        )
    ]


def held_out_image_ids(session: Session, project_id: int, share: float | None = None) -> list[int]:
    """The reviewed images held out for evaluation (sorted ids)."""
    held = held_out_set(session, project_id, share)
    return [i for i, _ in reviewed_images(session, project_id) if i in held]


def training_image_ids(
    session: Session, project: Project, requested: Sequence[int] | None
) -> list[int] | None:
    """The images a training may use: ``requested`` (or all) minus those set aside for
    scoring, reviewed or not (an image a model learnt from, even by its image label
    alone, could not score it later). None (= all images) when nothing is held out, so
    the trainer's own rule applies."""
    held = held_out_set(session, project.id)
    if not held:
        return None if requested is None else list(requested)
    if requested is None:
        requested = list(session.scalars(select(Image.id).where(Image.project_id == project.id)))
    return [int(i) for i in requested if int(i) not in held]


def held_out_waiting(session: Session, project_id: int, share: float) -> list[tuple[int, str]]:
    """(id, file name) of the images set aside for scoring that have no reviewed cell."""
    held = held_out_set(session, project_id, share)
    reviewed = {i for i, _ in reviewed_images(session, project_id)}
    return [
        (int(i), name or f"image {i}")
        for i, name in session.execute(
            select(Image.id, Image.original_filename)
            .where(Image.project_id == project_id, Image.id.in_(sorted(held - reviewed)))
            .order_by(Image.id)
        )
    ]


def held_out_advice(session: Session, project_id: int, share: float) -> str:
    """What would let a training be scored, in plain words, when no held-out image has
    reviewed cells yet: review one of the images marked for scoring, which the review
    queue shows first (``app.review.service``)."""
    if share <= 0:
        return (
            "no images are held out for scoring (held-out share 0): set a held-out share in "
            "the retraining policy, or promote by hand"
        )
    waiting = held_out_waiting(session, project_id, share)
    if not waiting and not held_out_set(session, project_id, share):
        return (
            "the project has too few photos to set one aside for scoring (1 in 4 at least "
            "are, once there are 4): upload more photos, review one marked for scoring and "
            "the next training will be scored"
        )
    if not waiting:
        return (
            "every image marked for scoring is reviewed, but none can score this model (it "
            "or the active model was trained on them, or their cells are all Unclassified): "
            "upload more photos and review one marked for scoring"
        )
    names = [name for _, name in waiting]
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    which = (
        f"the image marked for scoring ({shown}; the review queue shows it first)"
        if len(waiting) == 1
        else f"1 of the {len(waiting)} images marked for scoring ({shown}; the review queue "
        "shows one first)"
    )
    return f"review {which} and the next training will be scored against the active model"


def held_out_summary(session: Session, project_id: int, share: float) -> HeldOutSummary:
    reviewed = reviewed_images(session, project_id)
    held = held_out_set(session, project_id, share)
    ids = [i for i, _ in reviewed if i in held]
    return HeldOutSummary(
        share=share, reviewed_images=len(reviewed), held_out_images=len(ids), image_ids=ids
    )


# ------------------------------------------------------------------ thresholds


def last_training(session: Session, project_id: int, kind: str) -> Job | None:
    return session.scalars(
        select(Job)
        .where(
            Job.project_id == project_id,
            Job.kind == TRAIN_KINDS[kind],
            Job.state.in_(_COUNTED_STATES),
        )
        .order_by(Job.created_at.desc(), Job.id.desc())
        .limit(1)
    ).first()


def active_training(session: Session, project_id: int) -> Job | None:
    """The project's queued or running training (of any model, or Train's chain): while
    one runs no automatic training starts, so a project trains one model at a time."""
    return session.scalars(
        select(Job)
        .where(
            Job.project_id == project_id,
            Job.kind.in_(TRAINING_JOB_KINDS),
            Job.state.in_(_ACTIVE_STATES),
        )
        .order_by(Job.id)
        .limit(1)
    ).first()


def counts_since(
    session: Session, project_id: int, since: Any, until: Any = None
) -> tuple[int, int, int]:
    """(distinct reviewed cells changed, distinct images with a changed reviewed cell,
    distinct images whose label changed) after ``since`` (and up to ``until``). A cell
    set back to unreviewed counts as a change: the next training learns without it."""
    base = [LabelEvent.project_id == project_id]
    if since is not None:
        base.append(LabelEvent.created_at > since)
    if until is not None:
        base.append(LabelEvent.created_at <= until)
    cells = (
        select(LabelEvent.image_id, LabelEvent.row, LabelEvent.col)
        .where(*base, LabelEvent.row.is_not(None))
        .distinct()
        .subquery()
    )
    n_cells, n_images = session.execute(
        select(func.count(), func.count(distinct(cells.c.image_id))).select_from(cells)
    ).one()
    n_labels = (
        session.scalar(
            select(func.count(distinct(LabelEvent.image_id))).where(*base, LabelEvent.row.is_(None))
        )
        or 0
    )
    return int(n_cells or 0), int(n_images or 0), int(n_labels)


def next_training(session: Session, project: Project, policy: RetrainingPolicy) -> NextTraining:
    """When and why each kind trains next, from the counts since its last training."""
    kinds: list[KindStatus] = []
    running = active_training(session, project.id)
    counted: dict[Any, tuple[int, int, int]] = {}  # kinds trained together share a count
    for kind in policy.kinds:
        last = last_training(session, project.id, kind)
        since = last.created_at if last is not None else None
        if since not in counted:
            counted[since] = counts_since(session, project.id, since)
        cells, images, labels = counted[since]
        cells_needed = max(0, policy.min_new_cells - cells)
        images_needed = max(0, policy.min_new_reviewed_images - images)
        labels_needed = max(0, policy.min_new_image_labels - labels)
        passed = 0 in (cells_needed, images_needed, labels_needed)
        active = last if last is not None and last.state in _ACTIVE_STATES else None
        what = (
            f"{images} newly reviewed images (threshold {policy.min_new_reviewed_images}), "
            f"{cells} new reviewed cells (threshold {policy.min_new_cells}) and "
            f"{labels} new image labels (threshold {policy.min_new_image_labels}) "
            + ("since the last training" if last is not None else "so far (never trained)")
        )
        due = False
        if running is not None:
            reason = (
                f"training job #{running.id} is {running.state}; reviews saved meanwhile "
                f"count for the next one; {what}"
            )
        elif policy.mode == RetrainingMode.manual.value:
            reason = f"manual: trains only when started by hand; {what}"
        elif policy.frozen:
            reason = f"frozen: no automatic training; {what}"
        elif last is None:
            # Automatic training retrains: the first model comes from Train.
            reason = f"no model of this kind yet: Train makes the first; {what}"
        elif passed:
            due = True
            reason = f"due now: {what}"
        else:
            reason = (
                f"starts after {images_needed} more reviewed images, {cells_needed} more "
                f"reviewed cells or {labels_needed} more image labels; {what}"
            )
        kinds.append(
            KindStatus(
                kind=kind,
                last_training_job_id=last.id if last is not None else None,
                last_training_state=last.state if last is not None else None,
                last_training_at=since,
                active_job_id=active.id if active is not None else None,
                new_reviewed_cells=cells,
                new_reviewed_images=images,
                new_image_labels=labels,
                cells_needed=cells_needed,
                reviewed_images_needed=images_needed,
                image_labels_needed=labels_needed,
                due=due,
                reason=reason,
            )
        )
    summary = "; ".join(f"{k.kind}: {k.reason}" for k in kinds)
    return NextTraining(
        mode=policy.mode,
        frozen=policy.frozen,
        due=any(k.due for k in kinds),
        running_job_id=running.id if running is not None else None,
        summary=summary,
        kinds=kinds,
    )


def policy_read(session: Session, project: Project) -> PolicyRead:
    policy = get_policy(session, project.id)
    return PolicyRead(
        project_id=project.id,
        mode=policy.mode,
        frozen=policy.frozen,
        min_new_cells=policy.min_new_cells,
        min_new_image_labels=policy.min_new_image_labels,
        min_new_reviewed_images=policy.min_new_reviewed_images,
        kinds=list(policy.kinds),
        train_params=dict(policy.train_params or {}),
        held_out_share=policy.held_out_share,
        auto_promote=policy.auto_promote,
        promote_margin_f1_points=policy.promote_margin_f1_points,
        last_trigger=dict(policy.last_trigger or {}),
        updated_at=policy.updated_at,
        updated_by=policy.updated_by,
        defaults={
            **{k: (list(v) if isinstance(v, list) else v) for k, v in DEFAULTS.items()},
            # What a training uses for a setting train_params leaves out.
            "train_params": {kind: train_inputs(kind, {}) for kind in TRAIN_KINDS},
            # ... and what a retraining that continues from the serving model uses instead.
            "finetune_params": {kind: dict(values) for kind, values in FINETUNE_PARAMS.items()},
        },
        next_training=next_training(session, project, policy),
        held_out=held_out_summary(session, project.id, policy.held_out_share),
    )


# ------------------------------------------------------------------ held-out scores


def held_out_truth(
    session: Session, image_ids: Sequence[int]
) -> dict[int, dict[tuple[int, int], int]]:
    cells: dict[int, dict[tuple[int, int], int]] = {}
    if not image_ids:
        return cells
    for image_id, row, col, label in session.execute(
        select(PatchLabel.image_id, PatchLabel.row, PatchLabel.col, PatchLabel.label).where(
            PatchLabel.image_id.in_(list(image_ids)), CLASSIFIED_CELL
        )
    ):
        cells.setdefault(int(image_id), {})[(int(row), int(col))] = int(label)
    return cells


def score_predictions(
    truth: dict[int, dict[tuple[int, int], int]],
    grids: dict[int, Any],
    classes: Sequence[str],
) -> dict[str, Any]:
    """Per-class and overall F1, binary (presence) F1 and mean cover error per class
    (percentage points, over the reviewed cells of each image) with ``ml.metrics``."""
    y_true: list[int] = []
    y_pred: list[int] = []
    errors = []
    for image_id, cells in truth.items():
        grid = grids[image_id]
        t = [lab for (r, c), lab in cells.items() if r < grid.shape[0] and c < grid.shape[1]]
        p = [int(grid[r, c]) for (r, c) in cells if r < grid.shape[0] and c < grid.shape[1]]
        if not t:
            continue
        y_true.extend(t)
        y_pred.extend(p)
        errors.append(
            cover_error(
                percent_cover(np.asarray(p), len(classes)),
                percent_cover(np.asarray(t), len(classes)),
            )
        )
    report = classification_report(y_true, y_pred, classes).to_dict()
    mean_error = np.mean(np.stack(errors), axis=0) if errors else np.zeros(len(classes))
    return {
        "f1": report["f1"],
        "macro_f1": report["macro_f1"],
        "binary_f1": report["presence"]["f1"],
        "accuracy": report["accuracy"],
        "per_class": report["per_class"],
        "cover_error": {name: float(e) for name, e in zip(classes, mean_error, strict=True)},
        "confusion_matrix": report["confusion_matrix"],
        "cells": report["support"],
    }


__all__ = [
    "DEFAULTS",
    "PolicyError",
    "active_training",
    "check_train_params",
    "counts_since",
    "get_policy",
    "held_out_advice",
    "held_out_image_ids",
    "held_out_minimum",
    "held_out_rank",
    "held_out_set",
    "held_out_waiting",
    "is_held_out",
    "next_training",
    "policy_read",
    "score_predictions",
    "training_image_ids",
    "update_policy",
]
