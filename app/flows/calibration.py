"""Calibrated confidence for what serves: the temperature of a model version, fitted to
the project's held-out reviewed cells before its maps are written, and applied to every
map it makes (stored predictions and ``/predict``).

The temperature belongs to the registry version whose maps are stored (an ensemble row
or a single model), because the models' combination is what a person sees. It is
refitted whenever the held-out reviewed cells have changed since the last fit; when it
changes, the version's stored maps are rescaled to it (exact: the rescaling only needs
the stored probabilities), so the gallery, review queue, cover report and exports never
mix two calibrations. Without enough held-out cells it stays 1 and the version's
metrics say the confidence is not checked yet.
"""

from __future__ import annotations

import hashlib
import logging
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.flows.evaluation import trained_on
from app.images.models import Image
from app.modelversions.calibration import METRICS_KEY, temperature_of
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.predictions.service import upsert_prediction
from app.projects.models import Project
from app.retraining import service as retraining
from app.storage import Storage
from ml.calibration import MIN_CELLS, apply_temperature, calibrate
from ml.predictor import Predictor

log = logging.getLogger(__name__)


def _fingerprint(truth: dict[int, dict[tuple[int, int], int]]) -> str:
    """Identifies a set of reviewed cells, so an unchanged set is not refitted."""
    text = ";".join(
        f"{image}:" + ",".join(f"{r}.{c}={label}" for (r, c), label in sorted(cells.items()))
        for image, cells in sorted(truth.items())
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def refit(
    session: Session,
    project: Project,
    version: ModelVersion,
    predictor: Predictor,
    store: Storage,
) -> float:
    """Fit the version's temperature to the held-out reviewed cells its models did not
    train on (when they changed since the last fit), rescale its stored maps if the
    temperature moved, and return the temperature to state new maps with."""
    policy = retraining.get_policy(session, project.id)
    held = set(retraining.held_out_image_ids(session, project.id, policy.held_out_share))
    truth = retraining.held_out_truth(session, sorted(held - trained_on(session, version)))
    truth = {image: cells for image, cells in truth.items() if cells}
    previous = (version.metrics or {}).get(METRICS_KEY) or {}
    fingerprint = _fingerprint(truth)
    if previous.get("fingerprint") == fingerprint:
        return temperature_of(version)
    record = _fit(session, project, predictor, store, truth)
    record.update(fingerprint=fingerprint, fitted_at=utcnow().isoformat())
    old, new = temperature_of(version), float(record.get("temperature", 1.0))
    version.metrics = {**(version.metrics or {}), METRICS_KEY: record}
    if not np.isclose(old, new):
        rescaled = _rescale_stored(session, version.id, old, new)
        log.info("version %s: temperature %.3f -> %.3f, %s maps", version.id, old, new, rescaled)
    session.commit()
    return new


def _fit(
    session: Session,
    project: Project,
    predictor: Predictor,
    store: Storage,
    truth: dict[int, dict[tuple[int, int], int]],
) -> dict[str, Any]:
    cells = sum(len(c) for c in truth.values())
    if cells < MIN_CELLS:
        return {
            "temperature": 1.0,
            "cells": cells,
            "images": len(truth),
            "checked": False,
            "why": f"needs at least {MIN_CELLS} reviewed cells on photos set aside for "
            f"scoring; {cells} so far",
        }
    probs, labels, groups = [], [], []
    images = session.scalars(select(Image).where(Image.id.in_(list(truth))))
    for image in images:
        prediction = predictor.predict(store.read_bytes(image.sha256), name=str(image.id))
        grid = prediction.probs.reshape(prediction.rows, prediction.cols, -1)
        for (row, col), label in truth[image.id].items():
            if row < prediction.rows and col < prediction.cols:
                probs.append(grid[row, col])
                labels.append(label)
                groups.append(image.id)
    fitted = calibrate(np.asarray(probs), np.asarray(labels), np.asarray(groups))
    if fitted is None:
        return {
            "temperature": 1.0,
            "cells": len(labels),
            "images": len(set(groups)),
            "checked": False,
            "why": "needs reviewed cells on at least two photos set aside for scoring",
        }
    return {**fitted.to_json(), "checked": True}


def _rescale_stored(session: Session, version_id: int, old: float, new: float) -> int:
    """Restate the version's stored maps at temperature ``new`` (they were at ``old``):
    log p / new = (log p_old * old) / new, up to each cell's constant."""
    count = 0
    for row in session.scalars(select(Prediction).where(Prediction.model_version_id == version_id)):
        stored = np.asarray(row.probs, dtype=np.float64).reshape(row.rows * row.cols, -1)
        rescaled = apply_temperature(stored, new / old)
        upsert_prediction(
            session, row.image_id, version_id, row.rows, row.cols, rescaled, row.novelty
        )
        count += 1
    return count
