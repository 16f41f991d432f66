"""Patch classification scores and percent cover, in numpy alone.

Conventions follow scikit-learn's defaults so numbers can be compared with other
tools: a ratio whose denominator is zero (a class never predicted has no precision, a
class never present has no recall) is 0, silently; F1 is ``2 tp / (2 tp + fp + fn)``
(equal to the harmonic mean of precision and recall, and 0 when that is undefined).
"Overall" scores are averages weighted by each class's support, as in the paper's
tables; macro F1 averages over every class of the class list, including absent ones
(scikit-learn with ``labels=range(C)``). Class 0 is background: presence scores treat
every other class as "seagrass".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ml.errors import SeagrassError


def _labels(values: ArrayLike, num_classes: int, name: str) -> np.ndarray:
    array = np.asarray(values)
    if array.size and not np.issubdtype(array.dtype, np.integer):
        if not np.all(np.equal(np.mod(array, 1), 0)):
            raise SeagrassError(f"{name} must hold class indices (whole numbers)")
        array = array.astype(np.int64)
    array = array.reshape(-1).astype(np.int64)
    if array.size and (array.min() < 0 or array.max() >= num_classes):
        raise SeagrassError(f"{name} holds a class index outside 0..{num_classes - 1}")
    return array


def confusion_matrix(y_true: ArrayLike, y_pred: ArrayLike, num_classes: int) -> np.ndarray:
    """(C, C) counts: row = true class, column = predicted class (scikit-learn's layout)."""
    if num_classes < 1:
        raise SeagrassError(f"need at least 1 class, got {num_classes}")
    true = _labels(y_true, num_classes, "y_true")
    pred = _labels(y_pred, num_classes, "y_pred")
    if true.shape != pred.shape:
        raise SeagrassError(f"y_true has {true.size} labels but y_pred has {pred.size}")
    flat = np.bincount(true * num_classes + pred, minlength=num_classes * num_classes)
    return flat.reshape(num_classes, num_classes).astype(np.int64)


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    out = np.zeros(numerator.shape, dtype=np.float64)
    np.divide(numerator, denominator, out=out, where=denominator > 0)
    return out


def _scores(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-class precision, recall, F1 and support from a confusion matrix."""
    tp = np.diag(matrix).astype(np.float64)
    predicted = matrix.sum(axis=0).astype(np.float64)
    support = matrix.sum(axis=1).astype(np.float64)
    precision = _ratio(tp, predicted)
    recall = _ratio(tp, support)
    f1 = _ratio(2 * tp, predicted + support)
    return precision, recall, f1, support


def _weighted(values: np.ndarray, support: np.ndarray) -> float:
    total = support.sum()
    return float((values * support).sum() / total) if total > 0 else 0.0


@dataclass(frozen=True)
class ClassScore:
    name: str
    precision: float
    recall: float
    f1: float
    support: int


@dataclass(frozen=True)
class Report:
    """Scores of one set of predictions against the truth (fractions in 0..1)."""

    classes: tuple[str, ...]
    per_class: tuple[ClassScore, ...]
    precision: float  # support-weighted
    recall: float  # support-weighted (equals accuracy)
    f1: float  # support-weighted: the paper's "Overall F1"
    macro_f1: float
    accuracy: float
    # Background (class 0) vs any seagrass class.
    presence_f1: float  # F1 of "seagrass present" (scikit-learn's binary average)
    presence_precision: float
    presence_recall: float
    presence_background_f1: float
    presence_overall_f1: float  # support-weighted over the two, as the paper's Table 2
    confusion: np.ndarray
    support: int

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe: plain floats, ints, strings and lists."""
        return {
            "classes": list(self.classes),
            "per_class": {
                score.name: {
                    "precision": score.precision,
                    "recall": score.recall,
                    "f1": score.f1,
                    "support": score.support,
                }
                for score in self.per_class
            },
            "precision": self.precision,
            "recall": self.recall,
            "f1": self.f1,
            "macro_f1": self.macro_f1,
            "accuracy": self.accuracy,
            "presence": {
                "f1": self.presence_f1,
                "precision": self.presence_precision,
                "recall": self.presence_recall,
                "background_f1": self.presence_background_f1,
                "overall_f1": self.presence_overall_f1,
            },
            "confusion_matrix": self.confusion.tolist(),
            "support": self.support,
        }

    def format_table(self) -> str:
        """Per-class precision / recall / F1 in percent, then overall lines (paper Table 1)."""
        width = max(12, *(len(name) for name in self.classes))
        lines = [f"{'class':<{width}}  {'prec.':>7}  {'recall':>7}  {'F1':>7}  {'support':>8}"]
        for score in self.per_class:
            lines.append(
                f"{score.name:<{width}}  {100 * score.precision:7.2f}  "
                f"{100 * score.recall:7.2f}  {100 * score.f1:7.2f}  {score.support:8d}"
            )
        lines.append(
            f"{'overall':<{width}}  {100 * self.precision:7.2f}  {100 * self.recall:7.2f}  "
            f"{100 * self.f1:7.2f}  {self.support:8d}"
        )
        lines.append(f"macro F1 {100 * self.macro_f1:.2f}   accuracy {100 * self.accuracy:.2f}")
        lines.append(
            f"presence F1: background {100 * self.presence_background_f1:.2f}   "
            f"seagrass {100 * self.presence_f1:.2f}   overall {100 * self.presence_overall_f1:.2f}"
        )
        return "\n".join(lines)


def classification_report(y_true: ArrayLike, y_pred: ArrayLike, classes: Sequence[str]) -> Report:
    """Every score of ``Report`` for class indices into ``classes`` (class 0 background)."""
    classes = tuple(classes)
    if len(classes) < 2:
        raise SeagrassError(f"need at least 2 classes to score, got {list(classes)}")
    matrix = confusion_matrix(y_true, y_pred, len(classes))
    total = int(matrix.sum())
    if total == 0:
        raise SeagrassError("nothing to score: no labelled patches")
    precision, recall, f1, support = _scores(matrix)
    binary = np.array(
        [[matrix[0, 0], matrix[0, 1:].sum()], [matrix[1:, 0].sum(), matrix[1:, 1:].sum()]]
    )
    b_precision, b_recall, b_f1, b_support = _scores(binary)
    return Report(
        classes=classes,
        per_class=tuple(
            ClassScore(name, float(p), float(r), float(f), int(s))
            for name, p, r, f, s in zip(classes, precision, recall, f1, support, strict=True)
        ),
        precision=_weighted(precision, support),
        recall=_weighted(recall, support),
        f1=_weighted(f1, support),
        macro_f1=float(f1.mean()),
        accuracy=float(np.trace(matrix) / total),
        presence_f1=float(b_f1[1]),
        presence_precision=float(b_precision[1]),
        presence_recall=float(b_recall[1]),
        presence_background_f1=float(b_f1[0]),
        presence_overall_f1=_weighted(b_f1, b_support),
        confusion=matrix,
        support=total,
    )


def percent_cover(labels: ArrayLike, num_classes: int) -> np.ndarray:
    """Percent of cells per class (0..100, sums to 100) for one image's grid labels.

    ``labels`` is (N,) or (rows, cols) of class indices; cells count equally, which is
    exact for even grids and within a pixel row or column otherwise.
    """
    counts = cell_counts(labels, num_classes)
    return 100.0 * counts / counts.sum()


def cell_counts(labels: ArrayLike, num_classes: int) -> np.ndarray:
    """Cells per class, (C,) integers, for one image's grid labels (as ``percent_cover``)."""
    flat = _labels(labels, num_classes, "labels")
    if flat.size == 0:
        raise SeagrassError("cannot compute cover of an empty grid")
    return np.bincount(flat, minlength=num_classes)


def cover_error(pred_cover: ArrayLike, true_cover: ArrayLike) -> np.ndarray:
    """Absolute error per class, in percentage points; (..., C) inputs give (..., C)."""
    pred = np.asarray(pred_cover, dtype=np.float64)
    true = np.asarray(true_cover, dtype=np.float64)
    if pred.shape != true.shape:
        raise SeagrassError(f"cover shapes differ: {pred.shape} vs {true.shape}")
    return np.abs(pred - true)
