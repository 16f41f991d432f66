"""POST /api/v1/predict: the cover summary and the novelty indicator (models trained
before it answer "unknown"; a model with a summary of its training photos measures)."""

from __future__ import annotations

import pytest

from app.inference.schemas import PredictResponse
from ml.bundle import load_bundle, save_bundle
from ml.imageio import find_images
from ml.synthetic import make_survey
from ml.training.features import training_feature_summary
from tests.app.inference.conftest import CLASSES, InferEnv
from tests.app.inference.test_predict import post


@pytest.fixture(scope="session")
def summarised_seafeats(
    bundle_files: dict[str, bytes], tmp_path_factory: pytest.TempPathFactory
) -> bytes:
    """The untrained SeaFeats bundle with a summary of 12 synthetic survey photos."""
    folder = tmp_path_factory.mktemp("summarised")
    plain = folder / "plain.pt"
    plain.write_bytes(bundle_files["seafeats"])
    bundle = load_bundle(plain)
    survey = make_survey(folder / "survey", images=12, rows=5, cols=8, cell_size=(32, 32), seed=5)
    bundle.meta.features = training_feature_summary(bundle, find_images(survey.root), "cpu")
    assert bundle.meta.features is not None
    out = folder / "with-summary.pt"
    save_bundle(bundle, out)
    return out.read_bytes()


def test_cover_summary_matches_the_patches(infer_env: InferEnv, sample_bytes: bytes) -> None:
    response = post(infer_env, sample_bytes, project_id=infer_env.project_id)
    assert response.status_code == 200, response.text
    body = response.json()
    PredictResponse.model_validate(body)  # the documented schema (JSONResponse skips it)
    cover = body["cover"]
    assert cover["cells"] == len(body["patches"]) == 40
    assert [c["name"] for c in cover["classes"]] == CLASSES
    for entry in cover["classes"]:
        cells = sum(1 for p in body["patches"] if p["label"] == entry["name"])
        assert entry["cells"] == cells
        assert entry["percent"] == pytest.approx(100 * cells / 40, abs=1e-4)
    assert sum(c["percent"] for c in cover["classes"]) == pytest.approx(100.0, abs=1e-3)
    assert cover["unclassified"] == {"cells": 0, "percent": 0.0}


def test_models_without_a_summary_answer_unknown(infer_env: InferEnv, sample_bytes: bytes) -> None:
    body = post(infer_env, sample_bytes, project_id=infer_env.project_id).json()
    PredictResponse.model_validate(body)
    novelty = body["novelty"]
    assert novelty["status"] == "unknown" and novelty["flagged"] is False
    assert novelty["percentile"] is None and novelty["reason"]
    assert novelty["threshold_percentile"] == 99.0 and novelty["models"] == {}


def test_a_model_with_a_summary_measures_the_photo(
    infer_env: InferEnv, sample_bytes: bytes, summarised_seafeats: bytes
) -> None:
    version = infer_env.register("seafeats", summarised_seafeats, status="candidate")
    response = post(infer_env, sample_bytes, model_version_id=version)
    assert response.status_code == 200, response.text
    PredictResponse.model_validate(response.json())
    novelty = response.json()["novelty"]
    assert novelty["status"] in ("typical", "unusual")
    measured = novelty["models"]["seafeats"]
    assert measured["training_images"] == 12
    assert 0.0 <= novelty["percentile"] <= 100.0
    assert novelty["flagged"] == measured["flagged"] == (novelty["status"] == "unusual")
    assert measured["flagged"] == (measured["distance"] > measured["threshold_distance"])
