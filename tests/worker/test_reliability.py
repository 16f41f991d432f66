"""Failure handling with a real worker process on Redis: cancellation within a batch
and idempotent re-delivery of predict (SIGKILL is in test_sigkill.py)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from app.jobs import service as jobs
from app.jobs.models import Job
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from tests.support.factories import add_model_version, make_project
from tests.support.worker import WorkerProcess, wait_for
from tests.worker.conftest import Stack

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(180)]

LONG_TRAINING = {"epochs": 400, "patch_size": 32, "batch_size": 1, "init": "random"}
FINISHED = ("succeeded", "failed", "cancelled")


def submit(stack: Stack, project_id: int, kind: str, inputs: dict[str, object]) -> Job:
    with stack.factory() as session:
        return jobs.submit_job(
            session, stack.queue, project_id=project_id, kind=kind, inputs=inputs, user_id=None
        )


def versions_of(stack: Stack, job_id: int) -> int:
    with stack.factory() as session:
        return int(
            session.scalar(select(func.count(ModelVersion.id)).where(ModelVersion.job_id == job_id))
            or 0
        )


def training_started(job: Job) -> bool:
    return (
        job.state == "running"
        and job.progress > 0.06
        and job.stage not in ("starting", "preparing data")
    )


def test_cancel_stops_training_within_a_batch_and_keeps_no_model(
    stack: Stack, worker: WorkerProcess, tmp_path: Path
) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=4)
    job = submit(stack, survey.project_id, "train_seafeats", LONG_TRAINING)
    wait_for(stack.factory, job.id, training_started, 60, worker=worker)
    with stack.factory() as session:
        row = session.get(Job, job.id)
        assert row is not None
        jobs.cancel_job(session, row)
    asked = time.monotonic()
    done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 30, worker=worker)
    waited = time.monotonic() - asked
    assert done.state == "cancelled", done.error
    assert done.progress < 0.5 and waited < 10, (done.progress, waited)
    assert versions_of(stack, job.id) == 0
    with stack.factory() as session:
        row = session.get(Job, job.id)
        assert row is not None and row.exclusive_key is None  # the training slot is free again


def test_predict_redelivery_rewrites_the_same_rows(
    stack: Stack, worker: WorkerProcess, tmp_path: Path
) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=3, seed=4)
        version = add_model_version(session, stack.store, tmp_path, survey.project_id)
        registry.promote(session, version, None)
    job = submit(stack, survey.project_id, "predict", {"skip_existing": False})
    done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 60, worker=worker)
    assert done.state == "succeeded" and done.result["predicted"] == 3  # type: ignore[index]

    def rows() -> list[tuple[int, int, int]]:
        with stack.factory() as session:
            return [
                (p.id, p.image_id, p.model_version_id)
                for p in session.scalars(
                    select(Prediction).where(Prediction.model_version_id == version.id)
                )
            ]

    before = rows()
    assert len(before) == 3
    # Re-delivery after a lost worker: the row says running, the same message comes again.
    with stack.factory() as session:
        row = session.get(Job, job.id)
        assert row is not None
        row.state, row.finished_at = "running", None
        session.commit()
    stack.queue.send("seagrass.predict", {"job_id": job.id}, str(done.celery_task_id))
    redone = wait_for(
        stack.factory, job.id, lambda j: j.state in FINISHED and j.attempts == 2, 60, worker=worker
    )
    assert redone.state == "succeeded" and redone.result["predicted"] == 3  # type: ignore[index]
    assert rows() == before  # same rows, upserted in place
    # A duplicate of a finished job is dropped without running it.
    stack.queue.send("seagrass.predict", {"job_id": job.id}, "duplicate-delivery")
    deadline = time.monotonic() + 30
    while "duplicate-delivery" not in worker.text() or "skipped" not in worker.text():
        assert time.monotonic() < deadline, worker.text()[-2000:]
        time.sleep(0.1)
    with stack.factory() as session:
        final = session.get(Job, job.id)
        assert final is not None and final.attempts == 2 and final.state == "succeeded"
    assert rows() == before
