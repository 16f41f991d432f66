"""A version's maps are stated at a temperature fitted to the held-out reviewed cells:
fitted before its maps are written, kept while those cells stay the same, refitted
(with its stored maps restated) when they change, and said to be unchecked when there
are too few; /predict answers at the same temperature."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sqlalchemy import delete, select

from app.auth.models import Membership
from app.config import Settings
from app.flows import predicting
from app.images.models import Image
from app.jobs import service as jobs
from app.jobs.runner import run_job
from app.labels.models import PatchLabel
from app.modelversions import service as registry
from app.modelversions.calibration import temperature_of
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.retraining.models import RetrainingPolicy
from app.retraining.service import get_policy
from app.serving import predictors
from app.serving.service import runnable_members
from ml.calibration import apply_temperature
from tests.app.conftest import Api
from tests.support.factories import COLS, ROWS, SurveyProject, add_model_version, make_project


def _project(api: Api, tmp_path: Path, reviewed: int) -> tuple[SurveyProject, int]:
    """Photos whose reviewed cells are all set aside for scoring, and a model."""
    with api.app.state.sessionmaker() as session:
        survey = make_project(
            session, api.app.state.storage, tmp_path, images=10, reviewed=reviewed
        )
        policy = get_policy(session, survey.project_id)
        policy.held_out_share = 1.0
        if not isinstance(session.get(RetrainingPolicy, survey.project_id), RetrainingPolicy):
            session.add(policy)
        version = add_model_version(session, api.app.state.storage, tmp_path, survey.project_id)
        registry.promote(session, version, None)
        session.commit()
        return survey, version.id


def _predict(api: Api, settings: Settings, project_id: int, version_id: int) -> None:
    factory = api.app.state.sessionmaker
    with factory() as session:
        job = jobs.create_job(
            session,
            project_id=project_id,
            kind="predict",
            inputs=predicting.predict_inputs(version_id, None),
            user_id=None,
        )
        session.commit()
    assert run_job(factory, job.id, predicting.run_predict, settings) == "succeeded"


def _stored(api: Api, version_id: int) -> dict[int, np.ndarray]:
    with api.app.state.sessionmaker() as session:
        rows = session.scalars(select(Prediction).where(Prediction.model_version_id == version_id))
        return {
            r.image_id: np.asarray(r.probs, dtype=np.float64).reshape(ROWS * COLS, -1) for r in rows
        }


def _raw(api: Api, settings: Settings, version_id: int, image_id: int) -> np.ndarray:
    """What the models say of one photo before any calibration."""
    with api.app.state.sessionmaker() as session:
        version = session.get(ModelVersion, version_id)
        assert version is not None
        predictor = predictors.predictor_for(
            runnable_members(session, version), ROWS, COLS, settings
        )
        sha = session.get(Image, image_id).sha256
    return predictor.predict(api.app.state.storage.read_bytes(sha)).probs


def _review_as(api: Api, settings: Settings, version_id: int, every: int) -> None:
    """Relabel the reviewed cells so that the model is right on all but every
    ``every``-th of them (0: right on all): a model with something to calibrate."""
    with api.app.state.sessionmaker() as session:
        cells = list(session.scalars(select(PatchLabel).order_by(PatchLabel.id)))
        images = {c.image_id for c in cells}
    said = {i: _raw(api, settings, version_id, i).argmax(axis=1) for i in images}
    with api.app.state.sessionmaker() as session:
        for n, cell in enumerate(session.scalars(select(PatchLabel).order_by(PatchLabel.id))):
            label = int(said[cell.image_id][cell.row * COLS + cell.col])
            cell.label = (label + 1) % 4 if every and n % every == 0 else label
        session.commit()


def _calibration(api: Api, version_id: int) -> dict[str, object]:
    with api.app.state.sessionmaker() as session:
        version = session.get(ModelVersion, version_id)
        assert version is not None
        return dict(version.metrics["calibration"])


def test_maps_are_stored_at_the_temperature_fitted_to_reviewed_cells(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    survey, version_id = _project(api, tmp_path, reviewed=6)
    _review_as(api, settings, version_id, every=4)
    _predict(api, settings, survey.project_id, version_id)
    fitted = _calibration(api, version_id)
    assert fitted["checked"] is True
    assert fitted["cells"] == 6 * ROWS * COLS and fitted["images"] == 6
    temperature = float(fitted["temperature"])  # type: ignore[arg-type]
    # Right on 3 cells in 4, an untrained model's near-even probabilities are far too
    # unsure: the fit sharpens them, and says so in the cross-fitted error.
    assert temperature < 1.0
    assert float(fitted["ece"]) < float(fitted["ece_before"])  # type: ignore[arg-type]
    stored = _stored(api, version_id)
    assert set(stored) == set(survey.image_ids)
    image_id = survey.image_ids[0]
    raw = _raw(api, settings, version_id, image_id)
    assert np.allclose(stored[image_id], apply_temperature(raw, temperature), atol=1e-4)
    assert np.array_equal(stored[image_id].argmax(axis=1), raw.argmax(axis=1))


def test_unchanged_cells_keep_the_fit_and_new_ones_restate_stored_maps(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    survey, version_id = _project(api, tmp_path, reviewed=6)
    _review_as(api, settings, version_id, every=3)
    _predict(api, settings, survey.project_id, version_id)
    first = _calibration(api, version_id)
    _predict(api, settings, survey.project_id, version_id)
    assert _calibration(api, version_id)["fitted_at"] == first["fitted_at"]

    # Reviewers find the model right far more often than before: a new fit, sharper.
    _review_as(api, settings, version_id, every=12)
    with api.app.state.sessionmaker() as session:
        # And one photo's map is to be made again (as after a new upload).
        session.execute(delete(Prediction).where(Prediction.image_id == survey.image_ids[0]))
        session.commit()
    before = _stored(api, version_id)
    with api.app.state.sessionmaker() as session:
        job = jobs.create_job(
            session,
            project_id=survey.project_id,
            kind="predict",
            inputs=predicting.predict_inputs(version_id, [survey.image_ids[0]]),
            user_id=None,
        )
        session.commit()
    state = run_job(api.app.state.sessionmaker, job.id, predicting.run_predict, settings)
    assert state == "succeeded"
    second = _calibration(api, version_id)
    assert second["fitted_at"] != first["fitted_at"]
    old, new = float(first["temperature"]), float(second["temperature"])  # type: ignore[arg-type]
    assert new < old
    after = _stored(api, version_id)
    # Every stored map moved to the new temperature, not only the one re-predicted.
    untouched = survey.image_ids[-1]
    assert np.allclose(after[untouched], apply_temperature(before[untouched], new / old), atol=1e-4)


def test_too_few_reviewed_cells_leave_confidence_unchecked_and_says_why(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    survey, version_id = _project(api, tmp_path, reviewed=0)
    _predict(api, settings, survey.project_id, version_id)
    fitted = _calibration(api, version_id)
    assert fitted["checked"] is False and fitted["temperature"] == 1.0
    assert "needs at least 20 reviewed cells" in str(fitted["why"])
    with api.app.state.sessionmaker() as session:
        assert temperature_of(session.get(ModelVersion, version_id)) == 1.0


def test_predict_answers_at_the_versions_temperature(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    survey, version_id = _project(api, tmp_path, reviewed=6)
    _predict(api, settings, survey.project_id, version_id)
    owner = api.user("owner@example.org")
    with api.app.state.sessionmaker() as session:
        session.add(
            Membership(
                project_id=survey.project_id, user_id=api.users["owner@example.org"], role="admin"
            )
        )
        image = session.get(Image, survey.image_ids[0])
        assert image is not None
        data = api.app.state.storage.read_bytes(image.sha256)
        session.commit()
    response = api.client.post(
        f"/api/v1/predict?project_id={survey.project_id}",
        files={"file": ("photo.png", data, "image/png")},
        headers=owner,
    )
    assert response.status_code == 200, response.text
    answered = np.asarray([p["probs"] for p in response.json()["patches"]])
    stored = _stored(api, version_id)[survey.image_ids[0]]
    assert np.allclose(answered, stored, atol=1e-4)
