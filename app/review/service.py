"""The review queue (active learning) and the pseudo-label confusion matrix.

The queue ranks a project's images by where the models are least sure, from the stored
predictions of its active versions:

* per cell, the normalised entropy (0 certain .. 1 uniform) of the ensemble
  probabilities, or ``1 - margin`` between the two most probable classes;
* SeaFeats vs SeaCLIP disagreement: the two active versions' argmax differ;
* images whose predicted cells contradict their image label (a Ferny image with no
  Ferny cell, or mostly another seagrass class; a Background image mostly seagrass).

Reviewed cells are skipped. A cell's score is its uncertainty plus
``DISAGREEMENT_WEIGHT`` when the models disagree; an image's score is the mean of its
``TOP_CELLS`` highest-scoring unreviewed cells, plus ``CONTRADICTION_BONUS`` when it
contradicts its label, so those come first.

Images set aside for scoring (``app.retraining.service.held_out_set``) are woven in:
the first queued image and every ``SCORING_EVERY``-th after it is one of them, while
any is left, so a first review batch already lets the next training be scored (and a
kept candidate's advice, "review 1 of the images marked for scoring", points at the
queue's head). Each stream keeps its own ranking; the cursor remembers both.

The ensemble is rebuilt from stored probabilities exactly as ``ml.ensemble`` does from
logits: log-probabilities differ from logits by a per-cell constant, which the
standardisation removes.
"""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import ProblemError
from app.images.models import Image
from app.jobs.models import Job, JobKind, JobState
from app.labels.models import ImageLabel, PatchLabel
from app.modelversions.models import ModelKind, ModelStatus, ModelVersion
from app.predictions.models import Prediction
from app.projects.models import Project
from app.retraining.service import held_out_set
from app.serving.service import serving
from app.storage import Storage
from ml.datasets import class_folder_names

TOP_CELLS = 5
DISAGREEMENT_WEIGHT = 0.5
CONTRADICTION_BONUS = 1.0
UNCERTAIN_AT = 0.5
SCORE_DECIMALS = 6
# One queued image in this many is set aside for scoring (positions 1, 1 + N, ...):
# about the default held-out share, and 2 of a first batch of 8.
SCORING_EVERY = 4
SCORING_DETAIL = (
    "set aside for scoring: its reviewed cells check each new model and are never used to train"
)
Measure = Literal["entropy", "margin"]


# ------------------------------------------------------------------ maths


def ensemble_probs(probs: Sequence[np.ndarray]) -> np.ndarray:
    """(N, C) ensemble probabilities from models' (N, C) probabilities: ``ml.ensemble``
    on log-probabilities, which equals it on the logits."""
    if len(probs) == 1:
        return np.asarray(probs[0], dtype=np.float64)
    import torch

    from ml.ensemble import ensemble_logits

    logs = [
        torch.from_numpy(np.log(np.clip(np.asarray(p, dtype=np.float64), 1e-12, 1.0)))
        for p in probs
    ]
    out: np.ndarray = ensemble_logits(logs).double().numpy()
    return out


def entropy(probs: np.ndarray) -> np.ndarray:
    """Per-row entropy normalised by log(C): 0 certain, 1 uniform."""
    classes = probs.shape[1]
    if classes < 2:
        return np.zeros(len(probs))
    clipped = np.clip(probs, 1e-12, 1.0)
    values: np.ndarray = -(clipped * np.log(clipped)).sum(axis=1) / math.log(classes)
    return np.clip(values, 0.0, 1.0)


def margin(probs: np.ndarray) -> np.ndarray:
    if probs.shape[1] < 2:
        return np.ones(len(probs))
    top2 = np.sort(probs, axis=1)[:, -2:]
    values: np.ndarray = top2[:, 1] - top2[:, 0]
    return values


def contradiction(
    labels: np.ndarray, image_label: int | None, classes: Sequence[str]
) -> str | None:
    """Why the predicted cells contradict the image label, or None."""
    if image_label is None or not 0 <= image_label < len(classes) or labels.size == 0:
        return None
    counts = np.bincount(labels, minlength=len(classes))
    cells = int(labels.size)
    if image_label == 0:
        seagrass = int(counts[1:].sum())
        if seagrass * 2 > cells:
            return f"labelled {classes[0]} but {seagrass} of {cells} cells are predicted seagrass"
        return None
    name = classes[image_label]
    if counts[image_label] == 0:
        return f"labelled {name} but no cell is predicted {name}"
    others = counts.copy()
    others[0] = 0
    others[image_label] = 0
    top = int(others.argmax())
    if others[top] * 2 > cells:
        return (
            f"labelled {name} but {int(others[top])} of {cells} cells are predicted {classes[top]}"
        )
    return None


# ------------------------------------------------------------------ data


@dataclass
class RankedCell:
    row: int
    col: int
    score: float
    entropy: float
    margin: float
    label: str
    probs: list[float]
    labels_by_kind: dict[str, str] = field(default_factory=dict)
    disagree: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "row": self.row,
            "col": self.col,
            "score": self.score,
            "entropy": self.entropy,
            "margin": self.margin,
            "label": self.label,
            "probs": self.probs,
            "labels_by_kind": self.labels_by_kind,
            "disagree": self.disagree,
        }


@dataclass
class RankedImage:
    image_id: int
    filename: str
    label: int | None
    score: float
    uncertainty: float
    margin: float
    disagreements: int
    reviewed_cells: int
    cells_total: int
    reasons: list[dict[str, str]]
    cells: list[RankedCell]
    for_scoring: bool = False

    def to_dict(self, classes: Sequence[str]) -> dict[str, Any]:
        return {
            "image_id": self.image_id,
            "for_scoring": self.for_scoring,
            "filename": self.filename,
            "label": self.label,
            "label_name": classes[self.label]
            if self.label is not None and 0 <= self.label < len(classes)
            else None,
            "score": self.score,
            "uncertainty": self.uncertainty,
            "margin": self.margin,
            "disagreements": self.disagreements,
            "reviewed_cells": self.reviewed_cells,
            "cells_total": self.cells_total,
            "reasons": self.reasons,
            "cells": [cell.to_dict() for cell in self.cells],
        }


def _grid(row: Prediction, rows: int, cols: int, classes: int) -> np.ndarray | None:
    if (row.rows, row.cols) != (rows, cols):
        return None  # predicted on another grid: not comparable cell by cell
    probs = np.asarray(row.probs, dtype=np.float64)
    if probs.size != rows * cols * classes:
        return None
    return probs.reshape(rows * cols, classes)


def rank_images(
    session: Session, project: Project, measure: Measure = "entropy", top_cells: int = TOP_CELLS
) -> tuple[list[RankedImage], dict[str, int]]:
    """Every image with predictions and unreviewed cells, best to review first."""
    classes = project.class_names
    n_classes = len(classes)
    rows, cols = project.grid_rows, project.grid_cols
    # The models that serve the project, one per kind, and their ensemble row: members'
    # grids are compared cell by cell (the models disagreeing is the strongest signal).
    answer = serving(session, project.id)
    shown = [*answer.members, *([answer.version] if answer.version is not None else [])]
    kind_of = {version.id: version.kind for version in shown}
    models = {version.kind: version.id for version in shown}
    if not kind_of:
        return [], models
    by_image: dict[int, dict[str, np.ndarray]] = {}
    for prediction in session.scalars(
        select(Prediction)
        .join(Image, Image.id == Prediction.image_id)
        .where(Image.project_id == project.id, Prediction.model_version_id.in_(list(kind_of)))
    ):
        grid = _grid(prediction, rows, cols, n_classes)
        if grid is not None:
            by_image.setdefault(prediction.image_id, {})[kind_of[prediction.model_version_id]] = (
                grid
            )
    if not by_image:
        return [], models
    reviewed: dict[int, set[tuple[int, int]]] = {}
    for image_id, row, col in session.execute(
        select(PatchLabel.image_id, PatchLabel.row, PatchLabel.col).where(
            PatchLabel.image_id.in_(list(by_image))
        )
    ):
        reviewed.setdefault(image_id, set()).add((row, col))
    images = {
        image_id: (filename, label)
        for image_id, filename, label in session.execute(
            select(Image.id, Image.original_filename, ImageLabel.label)
            .outerjoin(ImageLabel, ImageLabel.image_id == Image.id)
            .where(Image.id.in_(list(by_image)))
        )
    }
    ranked = []
    for image_id, grids in by_image.items():
        item = _rank_one(
            image_id,
            grids,
            images.get(image_id, ("", None)),
            reviewed.get(image_id, set()),
            classes,
            rows,
            cols,
            measure,
            top_cells,
        )
        if item is not None:
            ranked.append(item)
    ranked.sort(key=lambda r: (-r.score, r.image_id))
    return ranked, models


def _rank_one(
    image_id: int,
    grids: dict[str, np.ndarray],
    info: tuple[str, int | None],
    reviewed: set[tuple[int, int]],
    classes: Sequence[str],
    rows: int,
    cols: int,
    measure: Measure,
    top_cells: int,
) -> RankedImage | None:
    cells_total = rows * cols
    open_cells = [i for i in range(cells_total) if divmod(i, cols) not in reviewed]
    if not open_cells:
        return None
    pair = [k for k in (ModelKind.seafeats.value, ModelKind.seaclip.value) if k in grids]
    if ModelKind.ensemble.value in grids:
        probs = grids[ModelKind.ensemble.value]
    elif pair:
        probs = ensemble_probs([grids[k] for k in pair])
    else:
        return None
    ent = entropy(probs)
    mar = margin(probs)
    uncertainty = ent if measure == "entropy" else 1.0 - mar
    labels = probs.argmax(axis=1)
    disagree = (
        grids[pair[0]].argmax(axis=1) != grids[pair[1]].argmax(axis=1)
        if len(pair) == 2
        else np.zeros(cells_total, dtype=bool)
    )
    scores = uncertainty + DISAGREEMENT_WEIGHT * disagree
    order = sorted(open_cells, key=lambda i: (-scores[i], i))
    top = order[: max(1, top_cells)]
    filename, image_label = info
    why = contradiction(labels, image_label, classes)
    score = float(np.mean([scores[i] for i in order[:TOP_CELLS]]))
    if why is not None:
        score += CONTRADICTION_BONUS
    reasons: list[dict[str, str]] = []
    if why is not None:
        reasons.append({"code": "contradicts_label", "detail": why})
    open_disagree = int(sum(bool(disagree[i]) for i in open_cells))
    if open_disagree:
        reasons.append(
            {
                "code": "models_disagree",
                "detail": f"SeaFeats and SeaCLIP disagree on {open_disagree} unreviewed cell(s)",
            }
        )
    if max(float(uncertainty[i]) for i in open_cells) >= UNCERTAIN_AT:
        reasons.append(
            {
                "code": "uncertain",
                "detail": f"ensemble {'entropy' if measure == 'entropy' else '1 - margin'} "
                f"up to {max(float(uncertainty[i]) for i in open_cells):.2f}",
            }
        )
    cells = [
        RankedCell(
            row=i // cols,
            col=i % cols,
            score=round(float(scores[i]), SCORE_DECIMALS),
            entropy=round(float(ent[i]), SCORE_DECIMALS),
            margin=round(float(mar[i]), SCORE_DECIMALS),
            label=classes[int(labels[i])],
            probs=[round(float(p), 5) for p in probs[i]],
            labels_by_kind={k: classes[int(grids[k][i].argmax())] for k in pair},
            disagree=bool(disagree[i]),
        )
        for i in top
    ]
    return RankedImage(
        image_id=image_id,
        filename=filename,
        label=image_label,
        score=round(score, SCORE_DECIMALS),
        uncertainty=round(float(np.mean([ent[i] for i in open_cells])), SCORE_DECIMALS),
        margin=round(float(np.mean([mar[i] for i in open_cells])), SCORE_DECIMALS),
        disagreements=open_disagree,
        reviewed_cells=cells_total - len(open_cells),
        cells_total=cells_total,
        reasons=reasons,
        cells=cells,
    )


Key = tuple[float, int]  # (score, image id) of the last item taken from a stream


def _key(item: RankedImage) -> Key:
    return item.score, item.image_id


def interleave(
    scoring: Sequence[RankedImage], training: Sequence[RankedImage], position: int = 0
) -> list[RankedImage]:
    """The two ranked streams as one queue: an image set aside for scoring at every
    ``SCORING_EVERY``-th place from the first (``position`` is the place of the first
    item), the other stream where one runs out."""
    out: list[RankedImage] = []
    s = t = 0
    while s < len(scoring) or t < len(training):
        slot = (position + len(out)) % SCORING_EVERY == 0
        if s < len(scoring) and (slot or t >= len(training)):
            out.append(scoring[s])
            s += 1
        else:
            out.append(training[t])
            t += 1
    return out


def encode_cursor(position: int, scoring: Key | None, training: Key | None) -> str:
    parts = [str(position)] + [
        "-" if key is None else f"{key[0]!r}:{key[1]}" for key in (scoring, training)
    ]
    return base64.urlsafe_b64encode("|".join(parts).encode()).decode().rstrip("=")


def _decode_key(text: str) -> Key | None:
    if text == "-":
        return None
    score, image_id = text.split(":")
    value = float(score)
    if not math.isfinite(value):
        raise ValueError(score)
    return value, int(image_id)


def decode_cursor(cursor: str) -> tuple[int, Key | None, Key | None]:
    """(place of the next item, last scoring key, last training key)."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        position, scoring, training = raw.split("|")
        if int(position) < 0:
            raise ValueError(position)
        return int(position), _decode_key(scoring), _decode_key(training)
    except (ValueError, UnicodeDecodeError, binascii.Error):
        raise ProblemError(422, "cursor: not a cursor this endpoint gave out") from None


def _after(items: Sequence[RankedImage], key: Key | None) -> list[RankedImage]:
    if key is None:
        return list(items)
    return [item for item in items if (-item.score, item.image_id) > (-key[0], key[1])]


def review_queue(
    session: Session,
    project: Project,
    *,
    limit: int,
    cursor: str | None,
    measure: Measure,
    top_cells: int,
) -> dict[str, Any]:
    ranked, models = rank_images(session, project, measure, top_cells)
    held = held_out_set(session, project.id)
    for item in ranked:
        item.for_scoring = item.image_id in held
        if item.for_scoring:
            item.reasons.insert(0, {"code": "for_scoring", "detail": SCORING_DETAIL})
    scoring = [item for item in ranked if item.for_scoring]
    training = [item for item in ranked if not item.for_scoring]
    scoring_total = len(scoring)
    position, last_scoring, last_training = 0, None, None
    if cursor is not None:
        position, last_scoring, last_training = decode_cursor(cursor)
        scoring, training = _after(scoring, last_scoring), _after(training, last_training)
    rest = interleave(scoring, training, position)
    page = rest[:limit]
    for item in page:
        if item.for_scoring:
            last_scoring = _key(item)
        else:
            last_training = _key(item)
    more = len(rest) > limit
    return {
        "items": [item.to_dict(project.class_names) for item in page],
        "next_cursor": encode_cursor(position + len(page), last_scoring, last_training)
        if more
        else None,
        "total": len(ranked),
        "for_scoring": scoring_total,
        "measure": measure,
        "models": models,
        "classes": project.class_names,
    }


# ------------------------------------------------------------------ pseudo-labels


def latest_pseudo_label_job(session: Session, project_id: int, job_id: int | None) -> Job | None:
    query = select(Job).where(
        Job.project_id == project_id,
        Job.kind == JobKind.pseudo_label.value,
        Job.state == JobState.succeeded.value,
    )
    if job_id is not None:
        job = session.scalar(query.where(Job.id == job_id))
        if job is None:
            raise ProblemError(404, f"no succeeded pseudo-label job {job_id} in this project")
        return job
    return session.scalar(query.order_by(Job.id.desc()).limit(1))


def inline_pseudo_labels(session: Session, project_id: int) -> tuple[int, str] | None:
    """(version id, cells key) of the newest SeaCLIP version (active first) whose
    training made its own pseudo-labels (no separate pseudo-label job)."""
    versions = session.scalars(
        select(ModelVersion)
        .where(ModelVersion.project_id == project_id, ModelVersion.kind == ModelKind.seaclip.value)
        .order_by(ModelVersion.id.desc())
    )
    found = [
        (v.status == ModelStatus.active.value, v.id, str(key))
        for v in versions
        if (key := ((v.hyperparameters or {}).get("pseudo_labels") or {}).get("cells_key"))
    ]
    if not found:
        return None
    _, version_id, key = max(found)
    return version_id, key


def read_pseudo_labels(
    storage: Storage, job: Job | str, classes: Sequence[str]
) -> dict[tuple[int, int, int], int]:
    """{(image id, row, col): class index} from a pseudo-label job's cells CSV.

    The job labels a training folder laid out as ``<class folder>/<image id>.<ext>``
    (app.flows.training_data.build_training_folder), so the key's stem is the id."""
    import tempfile

    from ml.labels import read_cell_label_rows

    key = job if isinstance(job, str) else (job.result or {}).get("cells_key")
    if not key:
        raise ProblemError(409, f"pseudo-label job {getattr(job, 'id', '?')} has no stored labels")
    index = {name: i for i, name in enumerate(classes)}
    index.update({name: i for i, name in enumerate(class_folder_names(classes))})
    with tempfile.TemporaryDirectory(prefix="seagrass-pseudo-") as tmp:
        path = Path(tmp) / "pseudo.csv"
        with storage.open(str(key)) as src:
            path.write_bytes(src.read())
        rows = read_cell_label_rows(path)
    out: dict[tuple[int, int, int], int] = {}
    for cell in rows:
        stem = Path(cell.image).stem
        if stem.isdigit() and cell.label in index:
            out[(int(stem), cell.row, cell.col)] = index[cell.label]
    return out


def pseudo_label_confusion(
    session: Session, storage: Storage, project: Project, job_id: int | None = None
) -> dict[str, Any]:
    """Confusion of CLIP pseudo-labels (columns) against human-reviewed cells (rows)."""
    from ml.metrics import classification_report, confusion_matrix

    classes = project.class_names
    n = len(classes)
    job = latest_pseudo_label_job(session, project.id, job_id)
    empty: dict[str, Any] = {
        "classes": classes,
        "pseudo_label_job_id": None,
        "cells_compared": 0,
        "matrix": [[0] * n for _ in range(n)],
        "agreement": None,
        "per_class": {},
        "source": None,
        "rows": "human-reviewed label",
        "columns": "CLIP pseudo-label",
    }
    source: Job | str
    if job is not None:
        source = job
        empty["source"] = {"kind": "pseudo_label_job", "id": job.id}
    else:
        inline = inline_pseudo_labels(session, project.id)
        if inline is None:
            return {**empty, "note": "no pseudo-labels in this project yet"}
        source = inline[1]
        empty["source"] = {"kind": "model_version", "id": inline[0]}
    pseudo = read_pseudo_labels(storage, source, classes)
    human = session.execute(
        select(PatchLabel.image_id, PatchLabel.row, PatchLabel.col, PatchLabel.label)
        .join(Image, Image.id == PatchLabel.image_id)
        .where(Image.project_id == project.id, PatchLabel.source == "human")
    ).all()
    truth: list[int] = []
    predicted: list[int] = []
    for image_id, row, col, label in human:
        found = pseudo.get((image_id, row, col))
        if found is not None and 0 <= label < n:
            truth.append(int(label))
            predicted.append(found)
    result = {
        **empty,
        "pseudo_label_job_id": job.id if job is not None else None,
        "cells_compared": len(truth),
    }
    if not truth:
        return {**result, "note": "no reviewed cell has a pseudo-label yet"}
    matrix = confusion_matrix(truth, predicted, n)
    report = classification_report(truth, predicted, classes)
    result.update(
        matrix=matrix.tolist(),
        agreement=float(np.trace(matrix)) / len(truth),
        per_class=report.to_dict().get("per_class", {}),
    )
    return result
