"""Survey cover statistics against simulated surveys whose true cover is known."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from ml.cover_stats import (
    MIN_CLUSTERS,
    Correction,
    ImageCells,
    confusion_counts,
    correction_matrix,
    cover_class,
    difference,
    estimate_correction,
    level_cover,
)
from ml.errors import SeagrassError

CLASSES = 4
# A biased model: every seagrass class is often called background.
BIASED = np.array(
    [
        [0.90, 0.04, 0.03, 0.03],
        [0.25, 0.65, 0.05, 0.05],
        [0.20, 0.05, 0.70, 0.05],
        [0.22, 0.04, 0.04, 0.70],
    ]
)


@dataclass
class Survey:
    truth: dict[tuple[int, int], np.ndarray]  # (site, survey) -> true cover, percent
    images: dict[tuple[int, int], list[ImageCells]]
    correction: Correction | None


def simulate(
    seed: int,
    *,
    sites: int = 20,
    surveys: int = 2,
    images_per_level: int = 15,
    cells: int = 100,
    reviewed_share: float = 0.3,
    reviewed_cells: int = 20,
    model: np.ndarray = BIASED,
) -> Survey:
    """Sites x surveys with a true cover each; images scatter around it, cells are drawn
    from the image's cover, the model mislabels cells by ``model``, and a share of the
    images have ``reviewed_cells`` cells reviewed by a person (known labels)."""
    rng = np.random.default_rng(seed)
    truth: dict[tuple[int, int], np.ndarray] = {}
    images: dict[tuple[int, int], list[ImageCells]] = {}
    pairs_true: list[np.ndarray] = []
    pairs_pred: list[np.ndarray] = []
    for site in range(sites):
        for survey in range(surveys):
            cover = rng.dirichlet([4.0, 2.5, 2.0, 2.0])
            truth[(site, survey)] = 100.0 * cover
            level = []
            for _ in range(images_per_level):
                image_cover = rng.dirichlet(25.0 * cover)
                true = rng.choice(CLASSES, size=cells, p=image_cover)
                pred = np.array([rng.choice(CLASSES, p=model[t]) for t in true])
                if rng.random() < reviewed_share:
                    seen = rng.permutation(cells)[:reviewed_cells]
                    mask = np.zeros(cells, dtype=bool)
                    mask[seen] = True
                    pairs_true.append(true[mask])
                    pairs_pred.append(pred[mask])
                    level.append(ImageCells(reviewed=true[mask], predicted=pred[~mask]))
                else:
                    level.append(ImageCells(reviewed=np.array([], int), predicted=pred))
            images[(site, survey)] = level
    correction = estimate_correction(
        np.concatenate(pairs_true), np.concatenate(pairs_pred), CLASSES, seed=seed
    )
    return Survey(truth, images, correction)


@pytest.fixture(scope="module")
def survey() -> Survey:
    return simulate(7)


def test_corrected_intervals_contain_the_true_cover(survey: Survey) -> None:
    """At least 90 % of the 95 % intervals (20 sites x 2 surveys x every class, and
    all seagrass together) contain the true cover."""
    assert survey.correction is not None
    hits = total = 0
    for key, level in survey.images.items():
        est = level_cover(level, CLASSES, survey.correction, seed=key[0] * 10 + key[1])
        assert est.low is not None and est.high is not None
        true = survey.truth[key]
        hits += int(np.sum((est.low <= true) & (true <= est.high)))
        total += CLASSES
        group = est.group([1, 2, 3])
        assert group.low is not None and group.high is not None
        hits += int(group.low <= true[1:].sum() <= group.high)
        total += 1
    assert total == 40 * 5
    assert hits / total >= 0.90, f"{hits}/{total} intervals hold the truth"


def test_corrected_cover_is_closer_to_the_truth_than_raw(survey: Survey) -> None:
    raw_error = corrected_error = 0.0
    raw_hits = 0
    for key, level in survey.images.items():
        raw = level_cover(level, CLASSES, None, replicates=300)
        corrected = level_cover(level, CLASSES, survey.correction, replicates=300)
        true = survey.truth[key]
        raw_error += float(np.abs(raw.mean - true).mean())
        corrected_error += float(np.abs(corrected.mean - true).mean())
        assert raw.low is not None and raw.high is not None
        raw_hits += int(np.sum((raw.low <= true) & (true <= raw.high)))
    assert corrected_error < 0.6 * raw_error
    # The raw intervals are honest about sampling only, so under this bias they miss.
    assert raw_hits / (40 * CLASSES) < 0.7


def test_an_unbiased_model_needs_no_correction() -> None:
    sim = simulate(3, sites=6, model=np.eye(CLASSES))
    assert sim.correction is not None
    np.testing.assert_allclose(sim.correction.inverse, np.eye(CLASSES), atol=1e-12)
    for level in sim.images.values():
        raw = level_cover(level, CLASSES, None, replicates=50)
        corrected = level_cover(level, CLASSES, sim.correction, replicates=50)
        np.testing.assert_allclose(raw.mean, corrected.mean, atol=1e-9)


def test_reviewed_cells_count_as_known() -> None:
    # Every cell reviewed: the correction has nothing to correct.
    counts = np.array([[5, 5], [0, 10]])
    correction = Correction(
        counts, correction_matrix(counts), np.stack([correction_matrix(counts)])
    )
    image = ImageCells(reviewed=np.array([0, 0, 1, 1]), predicted=np.array([], int))
    est = level_cover([image, image], 2, correction, replicates=20)
    np.testing.assert_allclose(est.mean, [50.0, 50.0])


def test_correction_inverts_the_confusion() -> None:
    counts = np.array([[80, 20], [30, 70]])
    inverse = correction_matrix(counts)
    m = counts / counts.sum(axis=1, keepdims=True)
    true = np.array([0.4, 0.6])
    np.testing.assert_allclose(inverse @ (m.T @ true), true)


def test_one_image_has_no_interval_and_says_so() -> None:
    est = level_cover([ImageCells(np.array([0, 1]), np.array([1, 1]))], 2, None)
    assert est.low is None and est.high is None and est.se is None
    assert est.note == "one image only: no interval"
    assert est.images == 1
    np.testing.assert_allclose(est.mean, [25.0, 75.0])
    assert est.group([1]).low is None


def test_a_group_interval_stays_within_0_and_100_percent() -> None:
    # Six images, nearly all seagrass: the summed classes' interval must not pass 100 %.
    rng = np.random.default_rng(0)
    shares = [(0, .5, .5, 0), (0, 0, .5, .5), (.6, .2, .2, 0), (0, .3, .3, .4), (.2, .4, .4, 0),
              (0, .5, 0, .5)]  # fmt: skip
    images = [ImageCells(np.array([], dtype=int), rng.choice(4, size=6, p=p)) for p in shares]
    group = level_cover(images, 4, None).group([1, 2, 3])
    assert group.low is not None and group.high is not None
    assert 0.0 <= group.low <= group.mean <= group.high <= 100.0


def test_no_labelled_cells_gives_no_cover() -> None:
    empty = ImageCells(np.array([], int), np.array([], int))
    est = level_cover([empty], 2, None)
    assert est.images == 0 and est.note == "no image has labelled cells"
    assert np.isnan(est.mean).all()


def test_classes_without_reviewed_cells_are_named() -> None:
    correction = estimate_correction(np.array([0, 0, 1]), np.array([0, 1, 1]), 3, replicates=10)
    assert correction is not None
    assert correction.uncorrected_classes == [2]
    assert correction.cells == 3
    assert estimate_correction(np.array([], int), np.array([], int), 3) is None


def test_transects_are_resampled_whole() -> None:
    rng = np.random.default_rng(1)
    images = [
        ImageCells(np.array([], int), rng.integers(0, 2, 20), cluster=f"T{i % MIN_CLUSTERS}")
        for i in range(12)
    ]
    est = level_cover(images, 2, None, replicates=100)
    assert est.unit == "transect" and est.units == MIN_CLUSTERS and est.images == 12
    two = [
        ImageCells(im.reviewed, im.predicted, cluster=f"T{i % 2}") for i, im in enumerate(images)
    ]
    fewer = level_cover(two, 2, None, replicates=100)
    assert fewer.unit == "image" and fewer.units == 12


def test_difference_between_surveys() -> None:
    rng = np.random.default_rng(2)

    def level(p: float) -> list[ImageCells]:
        return [ImageCells(np.array([], int), (rng.random(100) < p).astype(int)) for _ in range(20)]

    same = difference(
        level_cover(level(0.3), 2, None, seed=1), level_cover(level(0.3), 2, None, seed=2), [1]
    )
    changed = difference(
        level_cover(level(0.3), 2, None, seed=1), level_cover(level(0.6), 2, None, seed=2), [1]
    )
    assert changed.low is not None and changed.low > 0 and changed.p_value is not None
    assert changed.p_value < 0.01
    assert abs(changed.change - 30.0) < 8.0
    assert same.p_value is not None and same.p_value > 0.01
    single = level_cover(level(0.3)[:1], 2, None)
    assert difference(single, single, [1]).low is None


def test_cover_classes() -> None:
    assert [cover_class(v) for v in (0, 5, 5.1, 30, 75, 100)] == [
        "0-5",
        "0-5",
        "5-25",
        "25-50",
        "50-75",
        "75-100",
    ]
    with pytest.raises(SeagrassError):
        cover_class(101)
    with pytest.raises(SeagrassError):
        cover_class(5, [5])


def test_bad_labels_are_refused() -> None:
    with pytest.raises(SeagrassError, match="outside"):
        confusion_counts(np.array([0, 3]), np.array([0, 1]), 2)
    with pytest.raises(SeagrassError, match="reviewed labels but"):
        confusion_counts(np.array([0, 1]), np.array([0]), 2)
