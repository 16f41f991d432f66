"""ml.metrics against scikit-learn on random and edge-case labels."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from sklearn import metrics as skm

from ml.errors import SeagrassError
from ml.metrics import (
    classification_report,
    confusion_matrix,
    cover_error,
    percent_cover,
)

CLASSES = ("Background", "Ferny", "Rounded", "Strappy")


def _sk(y_true: np.ndarray, y_pred: np.ndarray, c: int) -> dict[str, object]:
    labels = list(range(c))
    p, r, f, s = skm.precision_recall_fscore_support(y_true, y_pred, labels=labels, zero_division=0)
    bt, bp = (y_true != 0).astype(int), (y_pred != 0).astype(int)
    _, _, bf, _ = skm.precision_recall_fscore_support(bt, bp, labels=[0, 1], zero_division=0)
    return {
        "p": p,
        "r": r,
        "f": f,
        "s": s,
        "wf": skm.f1_score(y_true, y_pred, labels=labels, average="weighted", zero_division=0),
        "wp": skm.precision_score(
            y_true, y_pred, labels=labels, average="weighted", zero_division=0
        ),
        "wr": skm.recall_score(y_true, y_pred, labels=labels, average="weighted", zero_division=0),
        "mf": skm.f1_score(y_true, y_pred, labels=labels, average="macro", zero_division=0),
        "acc": skm.accuracy_score(y_true, y_pred),
        "cm": skm.confusion_matrix(y_true, y_pred, labels=labels),
        "bf": skm.f1_score(bt, bp, zero_division=0),
        "bp": skm.precision_score(bt, bp, zero_division=0),
        "br": skm.recall_score(bt, bp, zero_division=0),
        "bbg": bf[0],
        "bw": skm.f1_score(bt, bp, labels=[0, 1], average="weighted", zero_division=0),
    }


def _check(y_true: np.ndarray, y_pred: np.ndarray, classes: tuple[str, ...]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # ours must not warn on zero division
        report = classification_report(y_true, y_pred, classes)
    ref = _sk(y_true, y_pred, len(classes))
    np.testing.assert_allclose([s.precision for s in report.per_class], ref["p"])
    np.testing.assert_allclose([s.recall for s in report.per_class], ref["r"])
    np.testing.assert_allclose([s.f1 for s in report.per_class], ref["f"])
    assert [s.support for s in report.per_class] == list(ref["s"])  # type: ignore[call-overload]
    assert report.f1 == pytest.approx(ref["wf"])
    assert report.precision == pytest.approx(ref["wp"])
    assert report.recall == pytest.approx(ref["wr"])
    assert report.macro_f1 == pytest.approx(ref["mf"])
    assert report.accuracy == pytest.approx(ref["acc"])
    np.testing.assert_array_equal(report.confusion, ref["cm"])
    np.testing.assert_array_equal(confusion_matrix(y_true, y_pred, len(classes)), ref["cm"])
    assert report.presence_f1 == pytest.approx(ref["bf"])
    assert report.presence_precision == pytest.approx(ref["bp"])
    assert report.presence_recall == pytest.approx(ref["br"])
    assert report.presence_background_f1 == pytest.approx(ref["bbg"])
    assert report.presence_overall_f1 == pytest.approx(ref["bw"])
    assert report.support == len(y_true)


@pytest.mark.parametrize("seed", range(8))
def test_random_labels_match_sklearn(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    y_true = rng.integers(0, 4, n)
    # Mostly right, like a trained model, so every branch gets counts.
    y_pred = np.where(rng.random(n) < 0.6, y_true, rng.integers(0, 4, n))
    _check(y_true, y_pred, CLASSES)


@pytest.mark.parametrize(
    ("y_true", "y_pred"),
    [
        ([0, 1, 1, 2, 2], [0, 1, 1, 1, 2]),  # Strappy never present nor predicted
        ([0, 1, 2, 3], [0, 0, 0, 0]),  # everything predicted background
        ([1, 2, 3, 1], [1, 2, 3, 1]),  # perfect, no background at all
        ([0, 0, 0], [1, 2, 3]),  # only background present, never predicted
        ([3], [2]),  # one wrong sample
        ([0, 0], [0, 0]),  # only background: presence F1 has no positives
    ],
)
def test_edge_cases_match_sklearn(y_true: list[int], y_pred: list[int]) -> None:
    _check(np.array(y_true), np.array(y_pred), CLASSES)


def test_two_class_project_and_2d_input() -> None:
    rng = np.random.default_rng(5)
    y_true, y_pred = rng.integers(0, 2, (5, 8)), rng.integers(0, 2, (5, 8))
    _check(y_true.ravel(), y_pred.ravel(), ("Background", "Seagrass"))
    two_d = classification_report(y_true, y_pred, ("Background", "Seagrass"))
    assert two_d.f1 == classification_report(y_true.ravel(), y_pred.ravel(), ("B", "S")).f1


def test_report_dict_is_json_and_table_lists_classes() -> None:
    report = classification_report([0, 1, 2, 3, 3], [0, 1, 2, 2, 3], CLASSES)
    data = json.loads(json.dumps(report.to_dict()))
    assert data["per_class"]["Strappy"] == {
        "precision": 1.0,
        "recall": 0.5,
        "f1": pytest.approx(2 / 3),
        "support": 2,
    }
    assert data["confusion_matrix"][3] == [0, 0, 1, 1]
    assert data["classes"] == list(CLASSES)
    table = report.format_table()
    for name in CLASSES:
        assert name in table
    assert "66.67" in table and "overall" in table


@pytest.mark.parametrize(
    ("y_true", "y_pred", "message"),
    [
        ([0, 1], [0], "y_pred has 1"),
        ([0, 4], [0, 1], "outside 0..3"),
        ([-1, 0], [0, 1], "outside 0..3"),
        ([0.5, 1], [0, 1], "whole numbers"),
        ([], [], "nothing to score"),
    ],
)
def test_bad_inputs_raise(y_true: list[float], y_pred: list[float], message: str) -> None:
    with pytest.raises(SeagrassError, match=message):
        classification_report(y_true, y_pred, CLASSES)


def test_percent_cover_and_error() -> None:
    grid = np.array([[0, 0, 1, 1], [3, 3, 3, 3]])
    cover = percent_cover(grid, 4)
    np.testing.assert_allclose(cover, [25.0, 25.0, 0.0, 50.0])
    assert cover.sum() == pytest.approx(100.0)
    np.testing.assert_allclose(percent_cover(grid.ravel(), 4), cover)
    np.testing.assert_allclose(cover_error(cover, [50.0, 0.0, 0.0, 50.0]), [25.0, 25.0, 0.0, 0.0])
    with pytest.raises(SeagrassError, match="cover shapes differ"):
        cover_error([1.0, 2.0], [1.0])
    with pytest.raises(SeagrassError, match="outside"):
        percent_cover([0, 5], 4)
    with pytest.raises(SeagrassError, match="empty"):
        percent_cover([], 4)
