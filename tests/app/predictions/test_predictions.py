"""Stored predictions on both databases: upserts are idempotent, the grid summary, and
the read API (per image and filtered by uncertainty, hostile filters refused)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from app.predictions import service as predictions
from app.predictions.models import Prediction
from app.serving.service import serving
from tests.app.conftest import JobsEnv, assert_problem
from tests.support.factories import add_model_version


def test_prediction_upsert_is_idempotent(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid, image_id = jobs_env.survey.project_id, jobs_env.survey.image_ids[0]
    probs = np.full((6, 4), 0.25)
    with api.app.state.sessionmaker() as session:
        version = add_model_version(session, api.app.state.storage, tmp_path, pid)
        predictions.upsert_prediction(session, image_id, version.id, 2, 3, probs)
        session.commit()
        first_id = session.scalar(select(Prediction.id))
        sharp = np.zeros((6, 4))
        sharp[:, 2] = 1.0
        predictions.upsert_prediction(session, image_id, version.id, 2, 3, sharp)
        session.commit()
        rows = list(session.scalars(select(Prediction)))
        assert len(rows) == 1 and rows[0].id == first_id
        assert rows[0].labels == [[2, 2, 2], [2, 2, 2]] and rows[0].uncertainty == pytest.approx(
            0.0, abs=1e-6
        )
        version_id = version.id
    uniform = predictions.grid_summary(probs, 2, 3)
    assert uniform["uncertainty"] == pytest.approx(1.0) and uniform["margin"] == pytest.approx(0.0)
    got = api.client.get(f"{jobs_env.base}/images/{image_id}/predictions", headers=owner).json()
    assert (
        len(got) == 1
        and got[0]["model_version_id"] == version_id
        and got[0]["labels"][0] == [2, 2, 2]
    )
    listed = api.client.get(
        f"{jobs_env.base}/predictions?max_uncertainty=0.1", headers=owner
    ).json()
    assert [p["image_id"] for p in listed] == [image_id]
    assert_problem(api.client.get(f"{jobs_env.base}/images/999999/predictions", headers=owner), 404)
    assert_problem(
        api.client.get(f"{jobs_env.base}/predictions?min_uncertainty=2", headers=owner), 422
    )
    with api.app.state.sessionmaker() as session:
        assert not serving(session, pid).answers
        assert session.scalar(select(func.count(Prediction.id))) == 1
