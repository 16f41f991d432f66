"""Temperature scaling: it recovers a known miscalibration, keeps every map's labels,
reports a cross-fitted error, and refuses inputs it cannot judge."""

from __future__ import annotations

import numpy as np
import pytest

from ml.calibration import (
    apply_temperature,
    calibrate,
    expected_calibration_error,
    fit_temperature,
)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def _cells(n: int, temperature: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose labels are drawn from softmax(z), but whose stated probabilities are
    softmax(z * temperature): the model says ``temperature`` times too little (T > 1
    would fix an overconfident one)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 3.0, size=(n, 4))
    truth = _softmax(z)
    labels = np.array([rng.choice(4, p=row) for row in truth])
    return _softmax(z * temperature), labels


def test_fit_recovers_the_temperature_that_made_the_probabilities() -> None:
    stated, labels = _cells(4000, 0.25)  # four times too unsure
    assert fit_temperature(stated, labels) == pytest.approx(0.25, rel=0.1)


def test_calibrated_confidence_matches_how_often_it_is_right() -> None:
    stated, labels = _cells(4000, 0.3, seed=1)
    fitted = fit_temperature(stated, labels)
    before = expected_calibration_error(stated, labels)
    after = expected_calibration_error(apply_temperature(stated, fitted), labels)
    assert before > 0.2
    assert after < 0.03


def test_rescaling_keeps_every_cells_label() -> None:
    stated, _ = _cells(500, 0.4, seed=2)
    for temperature in (0.05, 0.5, 3.0):
        scaled = apply_temperature(stated, temperature)
        assert np.array_equal(scaled.argmax(axis=1), stated.argmax(axis=1))
        assert np.allclose(scaled.sum(axis=1), 1.0)


def test_calibrate_reports_a_cross_fitted_error_on_unseen_images() -> None:
    stated, labels = _cells(1200, 0.3, seed=3)
    groups = np.repeat(np.arange(30), 40)
    result = calibrate(stated, labels, groups)
    assert result is not None
    assert result.cells == 1200 and result.images == 30
    assert result.temperature == pytest.approx(0.3, rel=0.2)
    assert result.ece_before > 0.2 and result.ece < 0.05
    assert set(result.to_json()) == {"temperature", "cells", "images", "ece_before", "ece"}


def test_too_few_cells_or_one_image_give_no_calibration() -> None:
    stated, labels = _cells(100, 0.3, seed=4)
    assert calibrate(stated[:10], labels[:10], np.arange(10)) is None
    assert calibrate(stated, labels, np.zeros(100, dtype=int)) is None


@pytest.mark.parametrize(
    ("probs", "labels", "fragment"),
    [
        (np.ones((3, 2)) / 2, np.array([0, 1]), "N labels"),
        (np.ones((2, 2)) / 2, np.array([0, 2]), "class indices"),
        (np.ones((0, 2)), np.array([], dtype=int), "no labelled cells"),
        (np.ones(4), np.array([0, 1, 0, 1]), "(N, C)"),
    ],
)
def test_bad_inputs_are_refused_with_the_reason(
    probs: np.ndarray, labels: np.ndarray, fragment: str
) -> None:
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        fit_temperature(probs, labels)


def test_a_temperature_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        apply_temperature(np.ones((1, 2)) / 2, 0.0)


def test_a_temperature_that_fails_on_unseen_photos_is_dropped() -> None:
    # One photo's model is four times too unsure, the other's four times too sure: a
    # temperature fitted on either makes the other worse, so none is applied.
    unsure, unsure_labels = _cells(200, 0.25, seed=6)
    sure, sure_labels = _cells(200, 4.0, seed=7)
    stated = np.concatenate([unsure, sure])
    labels = np.concatenate([unsure_labels, sure_labels])
    result = calibrate(stated, labels, np.repeat([0, 1], 200))
    assert result is not None
    assert result.temperature == 1.0
    assert result.ece == result.ece_before
