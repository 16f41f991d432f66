"""Scoring predictions (or the naive baseline) against patch-level truth.

Used by the ``evaluate`` CLI and by anything else that scores models (the service's
held-out evaluation, benchmarks):

* :func:`score_patch_set`: a DeepSeagrass-style patch test set (``DIR/<Class>/*``, each
  file one patch), each patch predicted as a 1 x 1 grid.
* :func:`score_images`: whole images predicted on the grid, scored on every cell a
  cells CSV labels (cells it leaves out are not scored).
* :func:`score_naive`: the naive baseline, every labelled cell gets its image's folder
  label.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ml.datasets import BACKGROUND, default_class_order, scan_images, scan_labelled_folder
from ml.errors import SeagrassError
from ml.image_prediction import ImagePrediction
from ml.labels import CellLabels, match_images, read_cell_labels
from ml.metrics import Report, classification_report, cover_error, percent_cover
from ml.predictor import Predictor

__all__ = ["Evaluation", "score_images", "score_naive", "score_patch_set"]

# Missing CSV images are listed in the error up to this many, to keep it one line.
MAX_LISTED = 5


@dataclass
class Evaluation:
    """Truth and predicted class indices for every scored patch, and what was skipped."""

    mode: str
    classes: list[str]
    y_true: np.ndarray
    y_pred: np.ndarray
    images: int
    skipped: list[str] = field(default_factory=list)
    # Mean absolute percent-cover error per class over images (whole-image modes).
    cover_error: dict[str, float] | None = None

    def report(self) -> Report:
        return classification_report(self.y_true, self.y_pred, self.classes)

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "mode": self.mode,
            "images": self.images,
            "scored_patches": int(self.y_true.size),
            "skipped": list(self.skipped),
            "report": self.report().to_dict(),
        }
        if self.cover_error is not None:
            data["cover_error"] = dict(self.cover_error)
        return data


def _progress(items: Sequence[Any], what: str) -> Iterable[Any]:
    # disable=None: a bar only when stderr is a terminal, so logs and tests stay clean.
    return tqdm(items, desc=what, unit="img", file=sys.stderr, disable=None, leave=False)


def _missing_error(missing: Sequence[str], labels_csv: Path, root: Path) -> SeagrassError:
    listed = ", ".join(missing[:MAX_LISTED]) + (", ..." if len(missing) > MAX_LISTED else "")
    return SeagrassError(
        f"{len(missing)} image(s) in {labels_csv} not found under {root}: {listed}"
    )


def _check_grid(labels: CellLabels, rows: int, cols: int, labels_csv: Path) -> None:
    for key, cells in labels.items():
        for row, col in cells:
            if row >= rows or col >= cols:
                raise SeagrassError(
                    f"{labels_csv}: {key} has a label for row {row} col {col}, outside the "
                    f"{rows} x {cols} grid; pass rows and cols that match the labels"
                )


class _CoverErrors:
    """Accumulates per-image percent-cover errors over the labelled cells."""

    def __init__(self, classes: Sequence[str]) -> None:
        self.classes = list(classes)
        self.errors: list[np.ndarray] = []

    def add(self, true: np.ndarray, pred: np.ndarray) -> None:
        count = len(self.classes)
        self.errors.append(cover_error(percent_cover(pred, count), percent_cover(true, count)))

    def mean(self) -> dict[str, float] | None:
        if not self.errors:
            return None
        means = np.mean(self.errors, axis=0)
        return {name: float(value) for name, value in zip(self.classes, means, strict=True)}


def score_patch_set(predictor: Predictor, root: Path) -> Evaluation:
    """Score a ``root/<Class>/*`` patch set; ``predictor`` should use a 1 x 1 grid."""
    if (predictor.rows, predictor.cols) != (1, 1):
        raise SeagrassError("a patch test set is scored on a 1 x 1 grid")
    classes, records = scan_labelled_folder(root, predictor.classes)
    truth = {record.path: classes.index(record.label or "") for record in records}
    skipped: list[str] = []
    y_true: list[int] = []
    y_pred: list[int] = []
    results = predictor.predict_many(
        _progress([record.path for record in records], "patches"),
        on_error=lambda source, exc: skipped.append(str(exc)),
    )
    for result in results:
        y_true.append(truth[Path(str(result.source))])
        y_pred.append(int(result.prediction.labels[0]))
    return Evaluation(
        mode="patches",
        classes=classes,
        y_true=np.asarray(y_true, dtype=np.int64),
        y_pred=np.asarray(y_pred, dtype=np.int64),
        images=len(y_true),
        skipped=skipped,
    )


def score_images(predictor: Predictor, root: Path, labels_csv: Path) -> Evaluation:
    """Score whole-image grid predictions on the cells that ``labels_csv`` labels."""
    classes = list(predictor.classes)
    labels = read_cell_labels(labels_csv, classes)
    if not labels:
        raise SeagrassError(f"{labels_csv} labels no cells")
    _check_grid(labels, predictor.rows, predictor.cols, labels_csv)
    paths = [record.path for record in scan_images(root)]
    matched, missing = match_images(labels, paths, root)
    if missing:
        raise _missing_error(missing, labels_csv, root)
    keys = list(matched)
    key_of = {matched[key]: key for key in keys}
    skipped: list[str] = []
    y_true: list[int] = []
    y_pred: list[int] = []
    covers = _CoverErrors(classes)
    results = predictor.predict_many(
        _progress([matched[key] for key in keys], "images"),
        on_error=lambda source, exc: skipped.append(str(exc)),
    )
    scored = 0
    for result in results:
        cells = labels[key_of[Path(str(result.source))]]
        predicted = _cell_labels(result.prediction, cells)
        true = np.asarray(list(cells.values()), dtype=np.int64)
        y_true.extend(true.tolist())
        y_pred.extend(predicted.tolist())
        covers.add(true, predicted)
        scored += 1
    return Evaluation(
        mode="images",
        classes=classes,
        y_true=np.asarray(y_true, dtype=np.int64),
        y_pred=np.asarray(y_pred, dtype=np.int64),
        images=scored,
        skipped=skipped,
        cover_error=covers.mean(),
    )


def _cell_labels(prediction: ImagePrediction, cells: dict[tuple[int, int], int]) -> np.ndarray:
    grid = prediction.grid_labels()
    return np.asarray([grid[row, col] for row, col in cells], dtype=np.int64)


def score_naive(root: Path, labels_csv: Path, classes: Sequence[str] | None = None) -> Evaluation:
    """The naive baseline: every labelled cell gets its image's folder label.

    Without ``classes`` the class list is the folder names and ``Background``, sorted,
    ``Background`` first (class 0 is background even when no image is all background);
    a CSV label that is not one of them is an error.
    """
    if classes is None and root.is_dir():
        folders = {p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")}
        classes = default_class_order(sorted(folders | {BACKGROUND}))
    classes, records = scan_labelled_folder(root, classes)
    labels = read_cell_labels(labels_csv, classes)
    if not labels:
        raise SeagrassError(f"{labels_csv} labels no cells")
    folder_label = {record.path: classes.index(record.label or "") for record in records}
    matched, missing = match_images(labels, list(folder_label), root)
    if missing:
        raise _missing_error(missing, labels_csv, root)
    y_true: list[int] = []
    y_pred: list[int] = []
    covers = _CoverErrors(classes)
    for key, path in matched.items():
        true = np.asarray(list(labels[key].values()), dtype=np.int64)
        predicted = np.full_like(true, folder_label[path])
        y_true.extend(true.tolist())
        y_pred.extend(predicted.tolist())
        covers.add(true, predicted)
    return Evaluation(
        mode="naive",
        classes=list(classes),
        y_true=np.asarray(y_true, dtype=np.int64),
        y_pred=np.asarray(y_pred, dtype=np.int64),
        images=len(matched),
        cover_error=covers.mean(),
    )
