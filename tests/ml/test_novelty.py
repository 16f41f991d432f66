"""The out-of-distribution indicator: its maths, bundles with and without the summary,
and a measured case (a real photo against a model trained on synthetic surveys)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ml.bundle import load_bundle, new_bundle, save_bundle
from ml.imageio import find_images
from ml.novelty import (
    QUANTILE_LEVELS,
    THRESHOLD_PERCENTILE,
    distance_percentile,
    image_novelty,
    measure,
    spread_indices,
    summarise_embeddings,
    valid_summary,
)
from ml.predictor import Predictor
from ml.synthetic import make_survey
from ml.training.seafeats import train_seafeats


def test_percentile_reads_the_quantiles_linearly() -> None:
    quantiles = list(np.linspace(1.0, 2.0, 101))  # distance 1 + p / 100 at level p
    assert distance_percentile(0.5, quantiles) == 0.0
    assert distance_percentile(1.0, quantiles) == 0.0
    assert distance_percentile(1.5, quantiles) == pytest.approx(50.0)
    assert distance_percentile(1.255, quantiles) == pytest.approx(25.5)
    assert distance_percentile(1.999, quantiles) == pytest.approx(99.9)
    assert distance_percentile(2.0, quantiles) == 100.0
    assert distance_percentile(7.0, quantiles) == 100.0


def test_percentile_of_tied_quantiles_counts_every_photo_at_that_distance() -> None:
    # Half the training photos sit at exactly distance 1: a photo there is further
    # than (or as far as) all of them.
    quantiles = [1.0] * 51 + list(np.linspace(1.0, 2.0, 51)[1:])
    assert distance_percentile(1.0, quantiles) == pytest.approx(50.0)
    assert distance_percentile(0.99, quantiles) == 0.0


def test_percentile_matches_the_share_of_training_distances_below() -> None:
    rng = np.random.default_rng(4)
    distances = rng.gamma(3.0, 1.0, size=20_000)
    quantiles = list(np.quantile(distances, QUANTILE_LEVELS / 100))
    for probe in (1.0, 2.5, 4.0, 8.0):
        share = 100.0 * float((distances < probe).mean())
        assert distance_percentile(probe, quantiles) == pytest.approx(share, abs=0.2)


def test_summary_distances_are_leave_one_out() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 16)) + 5.0
    summary = summarise_embeddings(x)
    assert summary["images"] == 30 and len(summary["quantiles"]) == 101
    # The largest training distance, measured to the statistics of the other 29.
    expected = []
    for i in range(30):
        others = np.delete(x, i, axis=0)
        std = others.std(axis=0)
        scale = std + 0.1 * std.mean() + 1e-6
        expected.append(np.sqrt((((x[i] - others.mean(axis=0)) / scale) ** 2).mean()))
    assert summary["quantiles"][-1] == pytest.approx(max(expected), rel=1e-5)
    assert summary["quantiles"][0] == pytest.approx(min(expected), rel=1e-5)
    # New draws of the same kind land in the training distances' range; far ones do not.
    fresh = [measure(summary, rng.normal(size=16) + 5.0)["percentile"] for _ in range(200)]
    assert 25.0 < float(np.mean(fresh)) < 75.0
    far = measure(summary, rng.normal(size=16) + 12.0)
    assert far["flagged"] and far["percentile"] == 100.0


def test_summary_is_small_and_bundled(tmp_path: Path) -> None:
    summary = summarise_embeddings(np.random.default_rng(1).random((50, 1280)))
    bundle = new_bundle("seafeats", ["Background", "Strappy"], rows=2, cols=2, patch_size=32)
    plain = tmp_path / "plain.pt"
    save_bundle(bundle, plain)
    bundle.meta.features = summary
    with_summary = tmp_path / "with.pt"
    save_bundle(bundle, with_summary)
    extra = with_summary.stat().st_size - plain.stat().st_size
    assert extra < 8 * 1024, f"the summary adds {extra} bytes"
    loaded = load_bundle(with_summary).meta.features
    assert loaded is not None and valid_summary(loaded, 1280)
    assert torch.equal(loaded["mean"], summary["mean"])


def test_a_bundle_without_summary_answers_unknown(tmp_path: Path) -> None:
    bundle = new_bundle("seafeats", ["Background", "Strappy"], rows=2, cols=2, patch_size=32)
    path = tmp_path / "old.pt"
    save_bundle(bundle, path)
    assert load_bundle(path).meta.features is None
    photo = np.random.default_rng(2).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    image = tmp_path / "photo.png"
    Image.fromarray(photo).save(image)
    novelty = Predictor([load_bundle(path)], device="cpu", precision="fp32").predict(image).novelty
    assert novelty is not None
    assert novelty["status"] == "unknown" and novelty["flagged"] is False
    assert novelty["percentile"] is None and novelty["reason"]


@pytest.mark.parametrize(
    "summary",
    [None, {}, {"version": 99}, {"version": 1, "mean": [1.0], "scale": [1.0], "quantiles": []}],
)
def test_unreadable_summaries_answer_unknown(summary: object) -> None:
    answer = image_novelty({"m": (summary, np.ones(4))})
    assert answer["status"] == "unknown" and answer["models"] == {}


def test_a_summary_of_another_width_answers_unknown() -> None:
    summary = summarise_embeddings(np.random.default_rng(3).random((10, 8)))
    assert image_novelty({"m": (summary, np.ones(4))})["status"] == "unknown"


def test_the_most_doubtful_model_speaks_for_an_ensemble() -> None:
    rng = np.random.default_rng(5)
    near = summarise_embeddings(rng.random((40, 8)))
    answer = image_novelty({"a": (near, rng.random(8)), "b": (near, rng.random(8) + 9.0)})
    assert answer["status"] == "unusual" and answer["flagged"]
    assert answer["percentile"] == answer["models"]["b"]["percentile"] == 100.0
    assert answer["threshold_percentile"] == THRESHOLD_PERCENTILE


def test_spread_indices_are_even_and_bounded() -> None:
    assert spread_indices(5, 10) == [0, 1, 2, 3, 4]
    picked = spread_indices(10_000, 100)
    assert len(picked) == 100 and picked[0] == 0 and picked[-1] == 9_999


@pytest.mark.slow
def test_a_real_photo_is_flagged_and_held_out_synthetic_ones_are_not(
    tmp_path: Path, sample_photo: Path
) -> None:
    # 3 x 3 cells of 64 px: large enough that the encoder sees texture, not a blur.
    train = make_survey(tmp_path / "train", images=24, rows=3, cols=3, cell_size=(64, 64), seed=3)
    held = make_survey(tmp_path / "held", images=12, rows=3, cols=3, cell_size=(64, 64), seed=11)
    out = tmp_path / "model.pt"
    train_seafeats(
        train.root,
        out=out,
        epochs=2,
        lr=1e-3,
        batch_size=4,
        rows=3,
        cols=3,
        patch_size=64,
        num_threads=1,
        device="cpu",
    )
    bundle = load_bundle(out)
    assert bundle.meta.features is not None and bundle.meta.features["images"] == 24
    predictor = Predictor([bundle], device="cpu", precision="fp32")
    held_out = [predictor.predict(path).novelty for path in find_images(held.root)]
    assert all(n is not None and n["status"] == "typical" for n in held_out), held_out
    assert max(n["percentile"] for n in held_out if n) < THRESHOLD_PERCENTILE
    real = predictor.predict(sample_photo).novelty
    assert real is not None and real["status"] == "unusual" and real["flagged"]
    assert real["percentile"] == 100.0
    # Not a near miss: well past the furthest training photo.
    model = real["models"]["seafeats"]
    assert model["distance"] > 2 * model["threshold_distance"]
