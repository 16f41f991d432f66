"""``GET /projects/{id}/progress``: the counts every screen's next-step prompt follows
from (images, tagged, models that answer, images they predicted, reviewed cells, a
training under way), and hostile requests."""

from __future__ import annotations

from pathlib import Path

from app.images.models import Image
from app.labels.models import ImageLabel, PatchLabel
from app.predictions.models import Prediction
from tests.app.conftest import JobsEnv, assert_problem
from tests.support.factories import COLS, ROWS, add_model_version


def test_progress_counts_what_the_project_holds(jobs_env: JobsEnv, tmp_path: Path) -> None:
    client, base, owner = jobs_env.api.client, jobs_env.base, jobs_env.owner
    first = client.get(f"{base}/progress", headers=owner)
    assert first.status_code == 200, first.text
    assert first.json() == {
        "images": 4,
        "unmappable": 0,
        "tagged": 4,
        "models": 0,
        "predicted": 0,
        "reviewed_cells": 0,
        "reviewed_images": 0,
        "training": False,
    }
    pid, ids = jobs_env.survey.project_id, jobs_env.survey.image_ids
    with jobs_env.api.app.state.sessionmaker() as session:
        version = add_model_version(
            session, jobs_env.api.app.state.storage, tmp_path, pid, status="active"
        )
        # A candidate's predictions are not what the project shows.
        other = add_model_version(session, jobs_env.api.app.state.storage, tmp_path, pid, seed=1)
        grid = [[[1.0, 0.0, 0.0, 0.0]] * COLS] * ROWS
        for image_id, model in [(ids[0], version), (ids[1], version), (ids[2], other)]:
            session.add(
                Prediction(
                    image_id=image_id,
                    model_version_id=model.id,
                    rows=ROWS,
                    cols=COLS,
                    probs=grid,
                    labels=[[0] * COLS] * ROWS,
                    uncertainty=0.1,
                    margin=0.5,
                )
            )
        session.add_all(PatchLabel(image_id=ids[3], row=0, col=c, label=0) for c in range(2))
        # A new photo nobody tagged yet.
        session.add(
            Image(
                project_id=pid,
                sha256="f" * 64,
                original_filename="new.png",
                width=10,
                height=10,
                size_bytes=1,
                mime="image/png",
            )
        )
        # A tagged photo too small for the grid: neither an image to map nor a tag.
        tiny = Image(
            project_id=pid,
            sha256="e" * 64,
            original_filename="tiny.png",
            width=1,
            height=1,
            size_bytes=1,
            mime="image/png",
            unmappable="too_small",
            unmappable_reason="Too small to map: 1x1 px",
        )
        session.add(tiny)
        session.flush()
        session.add(ImageLabel(image_id=tiny.id, label=1))
        session.commit()
    started = client.post(f"{base}/train", headers=owner)
    assert started.status_code == 202, started.text
    assert client.get(f"{base}/progress", headers=owner).json() == {
        "images": 5,
        "unmappable": 1,
        "tagged": 4,
        "models": 1,
        "predicted": 2,
        "reviewed_cells": 2,
        "reviewed_images": 1,
        "training": True,
    }


def test_hostile_progress_requests(jobs_env: JobsEnv) -> None:
    api = jobs_env.api
    client, base, owner = api.client, jobs_env.base, jobs_env.owner
    assert_problem(client.get("/api/v1/projects/999999/progress", headers=owner), 404)
    assert_problem(client.get("/api/v1/projects/ten/progress", headers=owner), 422)
    assert_problem(client.get("/api/v1/projects/-1/progress", headers=owner), 422)
    stranger = api.user("stranger@example.org")
    assert_problem(client.get(f"{base}/progress", headers=stranger), 404)
    assert_problem(client.get(f"{base}/progress"), 401)
    assert_problem(client.post(f"{base}/progress", headers=owner), 405)
