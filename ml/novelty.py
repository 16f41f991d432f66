"""How unlike its training photos a photo is: a measured out-of-distribution indicator.

A photo's *embedding* is the mean over its grid cells of the features the model's head
classifies (the encoder's pooled cell features, on the model's own inference path), so
training and prediction measure the same thing. Its *distance* is the root mean square
over feature dimensions of how many training spreads (standard deviations) it lies
from the training photos' mean. Each spread has a floor of a tenth of the mean spread:
a feature no training photo used then counts strongly when a photo uses it (what a
photo unlike them does), without dividing by zero.

At the end of training the bundle keeps a few KB: the mean and spread per feature
(float16) and the 101 quantiles (0 %, 1 %, ..., 100 %) of the training photos'
distances. Each training distance is measured to the mean and spread of the *other*
training photos (leave one out), so a new photo of the same kind is as far as a
training photo is: measured to statistics that include it, a training photo would look
closer than any new photo.

At prediction the photo's distance becomes a percentile of the training distances:
"further from the training photos than P % of them". Above :data:`THRESHOLD_PERCENTILE`
the photo is flagged ``unusual``. A bundle without the summary (written before it)
answers ``unknown``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

SUMMARY_VERSION = 1
METRIC = "standardised-rms"
# Flag photos further from the training photos than this percentile of their distances.
THRESHOLD_PERCENTILE = 99.0
QUANTILE_LEVELS = np.linspace(0.0, 100.0, 101)
# Training photos summarised: an even spread past this many (one more inference pass
# each at the end of training; 300 still leave 3 photos past the 99th percentile).
MAX_SUMMARY_IMAGES = 300
# A feature's spread is at least this share of the mean spread over features.
SPREAD_FLOOR = 0.1
_DIGITS = 6

STATUS_UNKNOWN = "unknown"
STATUS_TYPICAL = "typical"
STATUS_UNUSUAL = "unusual"


def _scale(std: np.ndarray) -> np.ndarray:
    """Spreads (..., D) with their floor: a share of the mean spread (and never 0)."""
    floor = SPREAD_FLOOR * std.mean(axis=-1, keepdims=True) + 1e-6
    return np.asarray(std + floor)


def _distance(vectors: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Root mean square over features of (x - mean) / scale; (..., D) -> (...)."""
    return np.asarray(np.sqrt((((vectors - mean) / scale) ** 2).mean(axis=-1)))


def summarise_embeddings(embeddings: np.ndarray) -> dict[str, Any]:
    """The bundle's summary of (N, D) training embeddings (N >= 2)."""
    x = np.asarray(embeddings, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 3:
        raise ValueError(f"need at least 3 embeddings as (N, D), got shape {x.shape}")
    count = x.shape[0]
    total, squares = x.sum(axis=0), (x**2).sum(axis=0)
    # Leave one out: each photo against the mean and spread of all the others.
    loo_mean = (total - x) / (count - 1)
    loo_var = np.maximum((squares - x**2) / (count - 1) - loo_mean**2, 0.0)
    distances = _distance(x, loo_mean, _scale(np.sqrt(loo_var)))
    quantiles = np.quantile(distances, QUANTILE_LEVELS / 100.0)
    mean = total / count
    std = np.sqrt(np.maximum(squares / count - mean**2, 0.0))
    return {
        "version": SUMMARY_VERSION,
        "metric": METRIC,
        "images": count,
        "mean": torch.from_numpy(mean).to(torch.float16),
        "scale": torch.from_numpy(_scale(std)).to(torch.float16),
        "quantiles": [round(float(v), _DIGITS) for v in quantiles],
    }


def valid_summary(summary: Any, dim: int | None = None) -> bool:
    """Whether ``summary`` is one this code reads (else the answer is "unknown")."""
    if not isinstance(summary, dict) or summary.get("version") != SUMMARY_VERSION:
        return False
    mean, scale, quantiles = summary.get("mean"), summary.get("scale"), summary.get("quantiles")
    if not isinstance(mean, torch.Tensor) or not isinstance(scale, torch.Tensor):
        return False
    if mean.ndim != 1 or mean.shape != scale.shape or not bool((scale > 0).all()):
        return False
    if not isinstance(quantiles, list) or len(quantiles) != len(QUANTILE_LEVELS):
        return False
    return dim is None or mean.shape[0] == dim


def distance_percentile(distance: float, quantiles: Sequence[float]) -> float:
    """Percent of training photos at ``distance`` or closer (0..100), read off the 101
    quantiles of their distances by linear interpolation."""
    levels = QUANTILE_LEVELS
    q = np.maximum.accumulate(np.asarray(quantiles, dtype=np.float64))
    if distance < q[0]:
        return 0.0
    if distance >= q[-1]:
        return 100.0
    # Among tied quantiles the highest level whose value the distance reaches counts.
    upper = int(np.searchsorted(q, distance, side="right"))
    lower = upper - 1
    span = q[upper] - q[lower]
    fraction = (distance - q[lower]) / span if span > 0 else 1.0
    return float(levels[lower] + fraction * (levels[upper] - levels[lower]))


def measure(summary: dict[str, Any], embedding: np.ndarray) -> dict[str, Any]:
    """One model's distance and percentile for one photo's (D,) embedding."""
    mean = summary["mean"].double().numpy()
    scale = summary["scale"].double().numpy()
    distance = float(_distance(np.asarray(embedding, dtype=np.float64), mean, scale))
    quantiles = summary["quantiles"]
    percentile = distance_percentile(distance, quantiles)
    threshold = float(np.interp(THRESHOLD_PERCENTILE, QUANTILE_LEVELS, quantiles))
    return {
        "distance": round(distance, _DIGITS),
        "percentile": round(percentile, 2),
        "threshold_distance": round(threshold, _DIGITS),
        "training_images": int(summary.get("images", 0)),
        "flagged": distance > threshold,
    }


def unknown(reason: str) -> dict[str, Any]:
    return {
        "status": STATUS_UNKNOWN,
        "flagged": False,
        "percentile": None,
        "distance": None,
        "threshold_percentile": THRESHOLD_PERCENTILE,
        "reason": reason,
        "models": {},
    }


def image_novelty(per_model: dict[str, tuple[Any, np.ndarray]]) -> dict[str, Any]:
    """The photo's indicator from each model's (summary, embedding).

    Models whose bundle has no (readable) summary are left out; the photo is as unusual
    as the most doubtful remaining model says. No summary at all: "unknown".
    """
    models = {
        name: measure(summary, embedding)
        for name, (summary, embedding) in per_model.items()
        if valid_summary(summary, int(np.asarray(embedding).shape[-1]))
    }
    if not models:
        return unknown("the model was trained before photos were compared with its training photos")
    worst = max(models.values(), key=lambda m: m["percentile"])
    return {
        "status": STATUS_UNUSUAL if any(m["flagged"] for m in models.values()) else STATUS_TYPICAL,
        "flagged": any(m["flagged"] for m in models.values()),
        "percentile": worst["percentile"],
        "distance": worst["distance"],
        "threshold_percentile": THRESHOLD_PERCENTILE,
        "reason": None,
        "models": models,
    }


def spread_indices(count: int, limit: int = MAX_SUMMARY_IMAGES) -> list[int]:
    """At most ``limit`` indices of ``count`` items, spread evenly over them."""
    if count <= limit:
        return list(range(count))
    return sorted({int(i) for i in np.linspace(0, count - 1, limit).round()})
