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


def test_stored_prediction_keeps_its_novelty(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid, (first, second) = jobs_env.survey.project_id, jobs_env.survey.image_ids[:2]
    probs = np.full((6, 4), 0.25)
    novelty = {
        "status": "unusual",
        "flagged": True,
        "percentile": 100.0,
        "distance": 5.8,
        "threshold_percentile": 99.0,
        "reason": None,
        "models": {
            "seafeats": {
                "distance": 5.8,
                "percentile": 100.0,
                "threshold_distance": 1.9,
                "training_images": 24,
                "flagged": True,
            }
        },
    }
    with api.app.state.sessionmaker() as session:
        version = add_model_version(session, api.app.state.storage, tmp_path, pid)
        predictions.upsert_prediction(session, first, version.id, 2, 3, probs, novelty)
        predictions.upsert_prediction(session, second, version.id, 2, 3, probs)
        session.commit()
    got = api.client.get(f"{jobs_env.base}/images/{first}/predictions", headers=owner).json()
    assert got[0]["novelty"] == novelty
    # Stored before it was measured (or by a model without a summary): null, not an error.
    got = api.client.get(f"{jobs_env.base}/images/{second}/predictions", headers=owner).json()
    assert got[0]["novelty"] is None
    # A re-run replaces it, as it replaces the probabilities.
    with api.app.state.sessionmaker() as session:
        predictions.upsert_prediction(session, first, version.id, 2, 3, probs)
        session.commit()
    got = api.client.get(f"{jobs_env.base}/images/{first}/predictions", headers=owner).json()
    assert got[0]["novelty"] is None


def test_cover_summary_counts_cells_as_the_exports_do() -> None:
    summary = predictions.cover_summary([0, 0, 1, 3, 3, 3, 3, 0], ["A", "B", "C", "D"])
    assert summary["cells"] == 8
    assert summary["classes"] == [
        {"name": "A", "cells": 3, "percent": 37.5},
        {"name": "B", "cells": 1, "percent": 12.5},
        {"name": "C", "cells": 0, "percent": 0.0},
        {"name": "D", "cells": 4, "percent": 50.0},
    ]
    assert summary["unclassified"] == {"cells": 0, "percent": 0.0}
