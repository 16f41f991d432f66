"""Confidence that means what it says: temperature scaling fitted to reviewed cells.

A model's class probabilities are only a ranking until they are checked against cells
a person labelled: the ensemble standardises each model's logits, which keeps a
four-class map near 40 % confidence even where it is nearly always right. Temperature
scaling divides the log-probabilities by one number ``T`` fitted to minimise the
negative log-likelihood of the reviewed cells; the ranking (and so every map) stays
the same, only the stated confidence moves.

The calibration error reported beside ``T`` is cross-fitted: each fold of images is
scored with a ``T`` fitted on the other folds, so the figure is what a person can
expect on photos the fit did not see, not how well ``T`` fits its own cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Temperatures searched (log-spaced bounds): wide enough for a 10x sharpening of the
# ensemble's standardised logits and a 10x softening of an overconfident model.
MIN_TEMPERATURE = 0.02
MAX_TEMPERATURE = 20.0
# Fewer reviewed cells than this give a temperature too noisy to trust.
MIN_CELLS = 20
ECE_BINS = 10
FOLDS = 5
_EPS = 1e-12


@dataclass(frozen=True)
class Calibration:
    """A fitted temperature and how well confidences match outcomes on reviewed cells.

    ``ece_before`` and ``ece`` are expected calibration errors (0-1): the mean gap, over
    confidence bins weighted by their cells, between stated confidence and the share
    right; ``ece`` is cross-fitted over ``images`` grouped folds."""

    temperature: float
    cells: int
    images: int
    ece_before: float
    ece: float

    def to_json(self) -> dict[str, float | int]:
        return {
            "temperature": round(self.temperature, 4),
            "cells": self.cells,
            "images": self.images,
            "ece_before": round(self.ece_before, 4),
            "ece": round(self.ece, 4),
        }


def apply_temperature(probs: np.ndarray, temperature: float) -> np.ndarray:
    """(N, C) probabilities rescaled as softmax(log p / T); rows keep their argmax."""
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    if temperature == 1.0:
        return probs
    scaled = np.log(np.clip(probs, _EPS, 1.0)) / temperature
    scaled -= scaled.max(axis=1, keepdims=True)
    out = np.exp(scaled)
    out = out / out.sum(axis=1, keepdims=True)
    return np.asarray(out.astype(probs.dtype, copy=False))


def _nll(log_probs: np.ndarray, labels: np.ndarray, temperature: float) -> float:
    scaled = log_probs / temperature
    scaled = scaled - scaled.max(axis=1, keepdims=True)
    log_norm = np.log(np.exp(scaled).sum(axis=1))
    return float((log_norm - scaled[np.arange(labels.size), labels]).mean())


def fit_temperature(probs: np.ndarray, labels: np.ndarray) -> float:
    """The temperature minimising the reviewed cells' negative log-likelihood.

    The likelihood is unimodal in log T for temperature scaling, so a golden-section
    search over the bounds finds it without a gradient."""
    probs, labels = _checked(probs, labels)
    log_probs = np.log(np.clip(probs, _EPS, 1.0))
    low, high = np.log(MIN_TEMPERATURE), np.log(MAX_TEMPERATURE)
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = high - ratio * (high - low), low + ratio * (high - low)
    fa, fb = _nll(log_probs, labels, np.exp(a)), _nll(log_probs, labels, np.exp(b))
    for _ in range(60):
        if fa <= fb:
            high, b, fb = b, a, fa
            a = high - ratio * (high - low)
            fa = _nll(log_probs, labels, np.exp(a))
        else:
            low, a, fa = a, b, fb
            b = low + ratio * (high - low)
            fb = _nll(log_probs, labels, np.exp(b))
    return float(np.exp((low + high) / 2.0))


def expected_calibration_error(
    probs: np.ndarray, labels: np.ndarray, bins: int = ECE_BINS
) -> float:
    """Top-label ECE: confidence bins of equal width, each weighted by its cells."""
    probs, labels = _checked(probs, labels)
    confidence = probs.max(axis=1)
    right = probs.argmax(axis=1) == labels
    # Bin i holds confidences in (i/bins, (i+1)/bins]; 0 joins the first bin.
    index = np.clip(np.ceil(confidence * bins).astype(int) - 1, 0, bins - 1)
    total = 0.0
    for b in range(bins):
        inside = index == b
        if inside.any():
            total += inside.sum() * abs(
                float(right[inside].mean()) - float(confidence[inside].mean())
            )
    return total / labels.size


def calibrate(
    probs: np.ndarray, labels: np.ndarray, groups: np.ndarray, folds: int = FOLDS
) -> Calibration | None:
    """Fit a temperature to reviewed cells (``groups``: each cell's image), with its
    cross-fitted error; None when there are too few cells or images to trust one. A
    temperature whose cross-fitted error is no better than none is dropped (1.0)."""
    probs, labels = _checked(probs, labels)
    groups = np.asarray(groups)
    if groups.shape != labels.shape:
        raise ValueError(f"groups must have one entry per cell, got {groups.shape}")
    images = np.unique(groups)
    if labels.size < MIN_CELLS or images.size < 2:
        return None
    temperature = fit_temperature(probs, labels)
    # Images go to folds in a fixed order, so the same cells give the same figure.
    fold_of = {image: i % min(folds, images.size) for i, image in enumerate(images)}
    fold = np.array([fold_of[g] for g in groups])
    held = np.empty_like(probs)
    for k in np.unique(fold):
        test = fold == k
        fitted = fit_temperature(probs[~test], labels[~test])
        held[test] = apply_temperature(probs[test], fitted)
    before = expected_calibration_error(probs, labels)
    cross_fitted = expected_calibration_error(held, labels)
    if cross_fitted >= before:
        # On photos the fit did not see, the temperature made confidence worse (too few
        # or too unlike photos to fit one): keep the model's own probabilities.
        temperature, cross_fitted = 1.0, before
    return Calibration(
        temperature=temperature,
        cells=int(labels.size),
        images=int(images.size),
        ece_before=before,
        ece=cross_fitted,
    )


def _checked(probs: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    probs = np.asarray(probs, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    if probs.ndim != 2 or labels.shape != (probs.shape[0],):
        raise ValueError(
            f"need (N, C) probabilities and N labels, got {probs.shape} and {labels.shape}"
        )
    if labels.size == 0:
        raise ValueError("no labelled cells to calibrate on")
    if labels.min() < 0 or labels.max() >= probs.shape[1]:
        raise ValueError(f"labels must be class indices below {probs.shape[1]}")
    return probs, labels
