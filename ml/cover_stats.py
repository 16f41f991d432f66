"""Survey-grade percent cover: means with bootstrap intervals, corrected for the model's
confusions.

Each image contributes two kinds of cells: cells a person reviewed (their class is
known) and cells only the model labelled. Percent cover of an image is over its
labelled cells, every cell counting the same. Cover from predictions is biased by the
model's confusions: if 20 % of Ferny cells are predicted Background, raw Ferny cover is
low by a fifth. The correction is the "adjusted classify and count" of quantification
learning: with ``M[t, p] = P(predicted p | true t)`` estimated from reviewed cells the
model also predicted, the predicted shares ``q`` of an image's unreviewed cells relate to
their true shares ``pi`` by ``q = M^T pi``, so ``pi = (M^T)^-1 q``. Reviewed cells keep
their label.

Because the correction is linear, the corrected mean over images equals the correction
applied to the mean, so a level's corrected cover is unbiased before it is put back on
the simplex (negative shares clipped, the rest rescaled to 100 %).

Intervals come from a bootstrap: each replicate resamples the level's images (or its
transects, when it has at least ``MIN_CLUSTERS`` of them, keeping a transect's images
together), with the spread widened by sqrt(n / (n - 1)) for n units, and, for
corrected cover, also resamples the reviewed cells the confusion
matrix is estimated from, so the interval carries the uncertainty of the correction
too. Everything is seeded; nothing here knows about the web service.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ml.errors import SeagrassError

# Replicates per bootstrap, and the interval's coverage.
REPLICATES = 1000
LEVEL = 0.95
# A level is resampled by transect when it has at least this many transects.
MIN_CLUSTERS = 3
# Replicates are drawn in blocks so a project of many images stays in modest memory.
_BLOCK = 100


@dataclass(frozen=True)
class ImageCells:
    """One image's labelled cells as class indices (Unclassified cells left out)."""

    reviewed: np.ndarray
    predicted: np.ndarray
    # The transect the image lies on, when it has one: the unit a level resamples.
    cluster: str | None = None

    @property
    def cells(self) -> int:
        return int(self.reviewed.size + self.predicted.size)


@dataclass(frozen=True)
class Correction:
    """The misclassification correction: ``inverse`` maps predicted shares to true
    shares; ``replicates`` are the same from bootstrap resamples of the reviewed cells."""

    counts: np.ndarray  # (C, C): reviewed (true) class by predicted class
    inverse: np.ndarray  # (C, C)
    replicates: np.ndarray  # (B, C, C)

    @property
    def cells(self) -> int:
        """How many reviewed cells the correction rests on."""
        return int(self.counts.sum())

    @property
    def cells_per_class(self) -> np.ndarray:
        return self.counts.sum(axis=1)

    @property
    def uncorrected_classes(self) -> list[int]:
        """Classes with no reviewed cell: the model is taken at its word for them, so
        their corrected cover is not reported."""
        return [int(c) for c in np.flatnonzero(self.cells_per_class == 0)]


def _check_labels(labels: np.ndarray, n_classes: int, name: str) -> np.ndarray:
    flat = np.asarray(labels, dtype=np.int64).reshape(-1)
    if flat.size and (flat.min() < 0 or flat.max() >= n_classes):
        raise SeagrassError(f"{name} holds a class outside 0..{n_classes - 1}")
    return flat


def confusion_counts(true: np.ndarray, pred: np.ndarray, n_classes: int) -> np.ndarray:
    """(C, C) counts of reviewed class (rows) by predicted class (columns)."""
    t = _check_labels(true, n_classes, "true labels")
    p = _check_labels(pred, n_classes, "predicted labels")
    if t.shape != p.shape:
        raise SeagrassError(f"{t.size} reviewed labels but {p.size} predicted labels")
    return np.bincount(t * n_classes + p, minlength=n_classes * n_classes).reshape(
        n_classes, n_classes
    )


def correction_matrix(counts: np.ndarray) -> np.ndarray:
    """``(M^T)^-1`` from confusion counts; a class with no reviewed cell keeps an identity
    row (the model is trusted for it), a singular matrix falls back to the pseudo-inverse."""
    counts = np.asarray(counts, dtype=np.float64)
    n = counts.shape[0]
    totals = counts.sum(axis=1, keepdims=True)
    rows = np.where(totals > 0, counts / np.where(totals > 0, totals, 1.0), np.eye(n))
    try:
        return np.linalg.inv(rows.T)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(rows.T)


def estimate_correction(
    true: np.ndarray,
    pred: np.ndarray,
    n_classes: int,
    *,
    replicates: int = REPLICATES,
    seed: int = 0,
) -> Correction | None:
    """The correction from reviewed cells (``true``) and what the model predicted for
    the same cells (``pred``); None without any such cell."""
    counts = confusion_counts(true, pred, n_classes)
    n = int(counts.sum())
    if n == 0:
        return None
    rng = np.random.default_rng(seed)
    flat = counts.reshape(-1).astype(np.float64)
    draws = rng.multinomial(n, flat / n, size=replicates).reshape(-1, n_classes, n_classes)
    return Correction(
        counts=counts,
        inverse=correction_matrix(counts),
        replicates=np.stack([correction_matrix(d) for d in draws]),
    )


def _to_simplex(cover: np.ndarray) -> np.ndarray:
    """Shares (..., C) clipped at 0 and rescaled to sum to 100 %."""
    clipped = np.clip(cover, 0.0, None)
    total = clipped.sum(axis=-1, keepdims=True)
    return np.where(total > 0, 100.0 * clipped / np.where(total > 0, total, 1.0), clipped)


@dataclass(frozen=True)
class Estimate:
    """Mean cover per class of one level, raw or corrected, with its spread.

    ``low``, ``high`` and ``se`` are None where there is no interval (fewer than two
    units to resample); ``note`` says why in words. ``replicates`` are kept so that
    groups of classes and differences between levels use the same resamples."""

    mean: np.ndarray  # (C,) percent
    se: np.ndarray | None
    low: np.ndarray | None
    high: np.ndarray | None
    replicates: np.ndarray | None  # (B, C)
    images: int
    units: int  # images, or transects when resampled by transect
    unit: str  # "image" or "transect"
    cells: int
    note: str | None = None

    def group(self, members: Sequence[int]) -> GroupEstimate:
        """The summed cover of ``members`` (e.g. every seagrass class)."""
        idx = list(members)
        mean = float(self.mean[idx].sum())
        if self.replicates is None:
            return GroupEstimate(mean, None, None, None)
        # Each class's replicates were widened on their own, so their sum can pass 100 %.
        reps = np.clip(self.replicates[:, idx].sum(axis=1), 0.0, 100.0)
        low, high = _percentiles(reps)
        return GroupEstimate(mean, float(reps.std(ddof=1)), float(low), float(high))


@dataclass(frozen=True)
class GroupEstimate:
    mean: float
    se: float | None
    low: float | None
    high: float | None


def _percentiles(reps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tail = 100.0 * (1.0 - LEVEL) / 2.0
    low, high = np.percentile(reps, [tail, 100.0 - tail], axis=0)
    return low, high


def _parts(images: Sequence[ImageCells], n_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Per image, the reviewed and the predicted cells' shares of all its cells (n, C)."""
    known = np.zeros((len(images), n_classes))
    guessed = np.zeros((len(images), n_classes))
    for i, image in enumerate(images):
        total = image.cells
        if total == 0:
            continue
        rev = _check_labels(image.reviewed, n_classes, "reviewed labels")
        pred = _check_labels(image.predicted, n_classes, "predicted labels")
        known[i] = np.bincount(rev, minlength=n_classes) / total
        guessed[i] = np.bincount(pred, minlength=n_classes) / total
    return known, guessed


def _units(images: Sequence[ImageCells]) -> tuple[np.ndarray, int, str]:
    """Each image's resampling unit (index), how many units, and what they are."""
    transects = {image.cluster for image in images if image.cluster is not None}
    if len(transects) < MIN_CLUSTERS:
        return np.arange(len(images)), len(images), "image"
    names: dict[str, int] = {}
    out = np.empty(len(images), dtype=np.int64)
    for i, image in enumerate(images):
        # An image on no transect is a unit of its own.
        key = image.cluster if image.cluster is not None else f"\0image-{i}"
        out[i] = names.setdefault(key, len(names))
    return out, len(names), "transect"


def level_cover(
    images: Sequence[ImageCells],
    n_classes: int,
    correction: Correction | None = None,
    *,
    replicates: int = REPLICATES,
    seed: int = 0,
) -> Estimate:
    """Mean cover of a level's images (each image with labelled cells weighs the same),
    raw when ``correction`` is None, else corrected, with a bootstrap interval."""
    kept = [image for image in images if image.cells > 0]
    cells = sum(image.cells for image in kept)
    if not kept:
        empty = np.full(n_classes, np.nan)
        return Estimate(
            empty, None, None, None, None, 0, 0, "image", 0, "no image has labelled cells"
        )
    known, guessed = _parts(kept, n_classes)
    inverse = correction.inverse if correction is not None else np.eye(n_classes)
    mean = _to_simplex(100.0 * (known.mean(axis=0) + inverse @ guessed.mean(axis=0)))
    unit_of, units, unit = _units(kept)
    if units < 2:
        note = f"one {unit} only: no interval"
        return Estimate(mean, None, None, None, None, len(kept), units, unit, cells, note)
    rng = np.random.default_rng(seed)
    reps = np.empty((replicates, n_classes))
    for start in range(0, replicates, _BLOCK):
        size = min(_BLOCK, replicates - start)
        unit_weights = rng.multinomial(units, np.full(units, 1.0 / units), size=size)
        weights = unit_weights[:, unit_of].astype(np.float64)  # (b, n images)
        weights /= weights.sum(axis=1, keepdims=True)
        k = weights @ known
        g = weights @ guessed
        if correction is None:
            block = k + g
        else:
            # Each replicate draws its own correction from the reviewed-cell bootstrap.
            pick = rng.integers(0, correction.replicates.shape[0], size=size)
            block = k + np.einsum("bij,bj->bi", correction.replicates[pick], g)
        reps[start : start + size] = _to_simplex(100.0 * block)
    # The bootstrap's spread is short by sqrt((n-1)/n) for n units; widen it about its
    # centre so small levels (a dozen images) are not over-confident.
    centre = reps.mean(axis=0)
    reps = np.clip(centre + (reps - centre) * np.sqrt(units / (units - 1)), 0.0, 100.0)
    low, high = _percentiles(reps)
    return Estimate(
        mean, reps.std(axis=0, ddof=1), low, high, reps, len(kept), units, unit, cells, None
    )


@dataclass(frozen=True)
class Difference:
    """Cover of a class group in survey B minus survey A, with its interval and a
    two-sided bootstrap p-value for 'no change'; None fields where either has no
    interval."""

    change: float
    low: float | None
    high: float | None
    p_value: float | None


def difference(first: Estimate, second: Estimate, members: Sequence[int]) -> Difference:
    """``second - first`` for the summed cover of ``members``, from the two levels'
    independent resamples (the images of two surveys are drawn independently)."""
    idx = list(members)
    change = float(second.mean[idx].sum() - first.mean[idx].sum())
    if first.replicates is None or second.replicates is None:
        return Difference(change, None, None, None)
    diffs = second.replicates[:, idx].sum(axis=1) - first.replicates[:, idx].sum(axis=1)
    low, high = _percentiles(diffs)
    below = float(np.mean(diffs <= 0.0))
    above = float(np.mean(diffs >= 0.0))
    p_value = min(1.0, 2.0 * min(below, above))
    return Difference(change, float(low), float(high), p_value)


# Cover classes as ecologists report them (percent bounds, upper bound inclusive).
DEFAULT_COVER_CLASSES: tuple[float, ...] = (0.0, 5.0, 25.0, 50.0, 75.0, 100.0)


def class_name(low: float, high: float) -> str:
    """A cover class's name from its edges, e.g. ``"5-25"``."""
    return f"{low:g}-{high:g}"


def cover_class(percent: float, bounds: Sequence[float] = DEFAULT_COVER_CLASSES) -> str:
    """The cover class a percentage falls in, e.g. ``"5-25"``; 0 falls in the first."""
    if not bounds or len(bounds) < 2:
        raise SeagrassError("cover classes need at least two bounds")
    if not bounds[0] <= percent <= bounds[-1]:
        raise SeagrassError(f"{percent} is outside {bounds[0]}..{bounds[-1]} %")
    for low, high in itertools.pairwise(bounds):
        if percent <= high:
            return class_name(low, high)
    return class_name(bounds[-2], bounds[-1])
