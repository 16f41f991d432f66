"""The predict job as a worker runs it (the task's message, the lifecycle, the runner)
over photos no model can map: stored before the size rule, truncated after storing, or
already marked. They are left out and marked, and the job ends saying so; a job over
only such photos ends with a clear message instead of "0/1 images". Both databases."""

from __future__ import annotations

import io
from pathlib import Path

from PIL import Image as PILImage

from app.images.models import Image
from app.jobs import service as jobs
from app.jobs.kinds import JOB_KINDS
from app.jobs.models import Job
from app.jobs.runner import run_task
from app.predictions.models import Prediction
from tests.app.conftest import JobsEnv
from tests.app.helpers import png_bytes
from tests.support.factories import add_model_version


def _photo_row(env: JobsEnv, name: str, data: bytes, width: int, height: int) -> int:
    """An image row over ``data`` as a store holds it, made without the upload checks
    (as rows made before them, or a file damaged in the store)."""
    app = env.api.app
    stored = app.state.storage.put_bytes(data)
    with app.state.sessionmaker() as session:
        image = Image(
            project_id=env.survey.project_id,
            sha256=stored.key,
            original_filename=name,
            width=width,
            height=height,
            size_bytes=stored.size,
            mime="image/jpeg",
        )
        session.add(image)
        session.commit()
        return image.id


def _run_predict(env: JobsEnv, params: dict[str, object]) -> Job:
    app = env.api.app
    with app.state.sessionmaker() as session:
        job = jobs.submit_job(
            session,
            app.state.queue,
            project_id=env.survey.project_id,
            kind="predict",
            inputs=params,
            user_id=None,
        )
        job_id = job.id
    state = run_task(app.state.sessionmaker, app.state.settings, JOB_KINDS["predict"], [job_id], {})
    assert state == "succeeded"
    with app.state.sessionmaker() as session:
        found = session.get(Job, job_id)
        assert found is not None
        session.expunge(found)
        return found


def test_predict_job_leaves_out_and_marks_what_cannot_be_mapped(
    jobs_env: JobsEnv, tmp_path: Path
) -> None:
    app, pid = jobs_env.api.app, jobs_env.survey.project_id
    with app.state.sessionmaker() as session:
        version = add_model_version(session, app.state.storage, tmp_path, pid)
        version_id = version.id
    whole = io.BytesIO()
    PILImage.new("RGB", (96, 64), (20, 90, 40)).save(whole, format="JPEG", quality=90)
    truncated = _photo_row(jobs_env, "cut.jpg", whole.getvalue()[:300], 96, 64)
    speck = _photo_row(jobs_env, "speck.png", png_bytes(1, 1), 1, 1)
    # Its row claims a size that fits the 2 x 3 grid; its file is 1 x 10000.
    liar = _photo_row(jobs_env, "sliver.png", png_bytes(1, 10000), 96, 64)

    done = _run_predict(jobs_env, {"model_version_id": version_id})
    assert done.result is not None and done.progress == 1.0
    assert done.result["predicted"] == 4 and done.result["failed"] == []
    assert done.result["cannot_map"] == 3
    assert done.message == "Predicted 4 of 4 images; 3 cannot be mapped (the gallery says why)"
    with app.state.sessionmaker() as session:
        marks = {
            i.id: (i.unmappable, i.unmappable_reason)
            for i in session.query(Image).filter(Image.id.in_([truncated, speck, liar]))
        }
        predicted = {p.image_id for p in session.query(Prediction)}
    assert predicted == set(jobs_env.survey.image_ids)
    assert marks[speck][0] == "too_small" and marks[speck][1].startswith("Too small to map: 1x1")
    # The file is smaller than its row says: judged by the file.
    assert marks[liar][0] == "too_small" and "1x10000 px" in marks[liar][1]
    kind, reason = marks[truncated]
    assert kind == "unreadable", reason
    assert reason.startswith("Cannot be read: the stored file does not open as a photo (corrupt")
    assert reason.endswith("Delete it and upload an intact copy.") and len(reason) <= 300

    # Again over only those: nothing is tried, and the job says why instead of "0/3".
    again = _run_predict(
        jobs_env, {"model_version_id": version_id, "image_ids": [truncated, speck, liar]}
    )
    assert again.result == {
        "model_version_id": version_id,
        "predicted": 0,
        "skipped_existing": 0,
        "cannot_map": 3,
        "failed": [],
    }
    assert again.progress == 1.0
    assert again.message == (
        "Nothing to predict: the 3 photos asked for cannot be mapped "
        "(too small for the grid or unreadable); the gallery says why"
    )
    # And a job whose photos are all predicted already says that.
    skipped = _run_predict(jobs_env, {"model_version_id": version_id, "skip_existing": True})
    assert skipped.result is not None and skipped.result["skipped_existing"] == 4
    assert skipped.message == (
        "Nothing new to predict: 4 already predicted; 3 cannot be mapped (the gallery says why)"
    )
