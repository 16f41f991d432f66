"""Nothing lost when the worker dies: SIGKILL of a whole worker (solo pool) on Redis
during a training and during a batch of predictions, then a new worker. The new
worker's start-up reaper queues the lost job again; a training goes on from its last
saved epoch; a job lost more than ``job_max_attempts`` times fails with the reason."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import torch
from sqlalchemy import func, select

from app.images.models import Image
from app.jobs import service as jobs
from app.jobs.models import Job
from app.labels.models import PatchLabel
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from ml.bundle import load_bundle
from tests.support.factories import COLS, ROWS, add_model_version, make_project
from tests.support.worker import WorkerProcess, wait_for
from tests.worker.conftest import Stack
from tests.worker.test_reliability import FINISHED, submit, versions_of

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(300)]

EPOCHS = 5
TRAINING = {"epochs": EPOCHS, "patch_size": 32, "batch_size": 1, "init": "random"}
# Past SEAGRASS_JOB_STALE_AFTER_S=3 of the tests' workers, so the next one reaps.
STALE_WAIT_S = 3.5


def checkpoint_of(stack: Stack, job_id: int) -> Path:
    """Where the training job's checkpoint lives: its fixed folder in the scratch dir."""
    return stack.root / "tmp" / f"train-{job_id}" / "model.pt.ckpt"


def saved_epoch(path: Path) -> int:
    """The completed epochs of a checkpoint (written atomically, so always readable)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, EOFError, RuntimeError):
        return 0
    return int(payload["epoch"])


def kill_after_epoch(stack: Stack, job_id: int, worker: WorkerProcess, epoch: int) -> int:
    """SIGKILL the worker once the job has saved ``epoch`` epochs; return what it had."""
    path = checkpoint_of(stack, job_id)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        seen = saved_epoch(path) if path.is_file() else 0
        if seen >= epoch:
            worker.kill()
            return seen
        assert worker.process.poll() is None, worker.text()[-3000:]
        time.sleep(0.02)
    raise AssertionError(f"no checkpoint of epoch {epoch}:\n{worker.text()[-3000:]}")


def assert_left_running(stack: Stack, job_id: int) -> None:
    with stack.factory() as session:
        row = session.get(Job, job_id)
        assert row is not None and row.state == "running"  # what the kill left behind


def test_killed_training_resumes_from_its_last_epoch(stack: Stack, tmp_path: Path) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=4, seed=11)
    victim = stack.worker("train-victim").wait_ready()
    try:
        job = submit(stack, survey.project_id, "train_seafeats", TRAINING)
        killed_at = kill_after_epoch(stack, job.id, victim, 2)
    finally:
        victim.discard()
    assert 2 <= killed_at < EPOCHS
    assert_left_running(stack, job.id)
    time.sleep(STALE_WAIT_S)

    second = stack.worker("train-second").wait_ready()
    try:
        done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 90, worker=second)
    finally:
        second.discard()
    assert done.state == "succeeded", f"{done.error}\n{second.text()[-3000:]}"
    assert done.attempts == 2
    resumed = (done.result or {})["resumed_after_epoch"]
    # It went on after the epoch the kill left saved (or one more finished meanwhile).
    assert killed_at <= resumed < EPOCHS
    assert f"resumed from epoch {resumed} of {EPOCHS}" in done.message
    assert versions_of(stack, job.id) == 1
    with stack.factory() as session:
        version = session.scalars(select(ModelVersion).where(ModelVersion.job_id == job.id)).one()
        path = tmp_path / "version.pt"
        path.write_bytes(stack.store.read_bytes(str(version.file_key)))
    bundle = load_bundle(path)  # whole and loadable
    provenance = bundle.meta.provenance
    assert provenance["epochs_run"] == EPOCHS and len(provenance["history"]) == EPOCHS
    # The second attempt ran only the epochs after the checkpoint, not all of them.
    assert provenance["resumed_after_epoch"] == resumed
    assert provenance["epochs_this_session"] == EPOCHS - resumed < EPOCHS
    assert not checkpoint_of(stack, job.id).parent.exists()  # removed once trained


def test_training_lost_too_often_fails_and_a_retry_resumes(stack: Stack, tmp_path: Path) -> None:
    # One attempt allowed, so one loss is one too many (the reaper's unit tests count
    # further attempts); the same worker then runs the Retry.
    limit = {"SEAGRASS_JOB_MAX_ATTEMPTS": "1"}
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=4, seed=12)
    victim = stack.worker("lost-once", **limit).wait_ready()
    try:
        job = submit(stack, survey.project_id, "train_seafeats", TRAINING)
        kill_after_epoch(stack, job.id, victim, 2)
    finally:
        victim.discard()
    assert_left_running(stack, job.id)
    time.sleep(STALE_WAIT_S)

    last = stack.worker("lost-last", **limit).wait_ready()
    try:
        failed = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 30, worker=last)
        assert failed.state == "failed", failed.message
        assert "stopped sending heartbeats" in (failed.error or "")
        assert "1 times; giving up: retry the job" in (failed.error or "")
        assert failed.exclusive_key is None and versions_of(stack, job.id) == 0
        saved = saved_epoch(checkpoint_of(stack, job.id))
        assert saved >= 2  # the checkpoint waits for a Retry

        with stack.factory() as session:
            row = session.get(Job, job.id)
            assert row is not None
            retry = jobs.retry_job(session, stack.queue, row, None)
        done = wait_for(stack.factory, retry.id, lambda j: j.state in FINISHED, 90, worker=last)
    finally:
        last.discard()
    assert done.state == "succeeded", done.error
    assert done.retry_of == job.id and done.attempts == 1
    assert saved <= (done.result or {})["resumed_after_epoch"] < EPOCHS
    assert versions_of(stack, retry.id) == 1 and versions_of(stack, job.id) == 0
    assert not checkpoint_of(stack, job.id).parent.exists()


def predictions_of(stack: Stack, version_id: int) -> dict[int, list[Any]]:
    with stack.factory() as session:
        rows = session.scalars(
            select(Prediction).where(Prediction.model_version_id == version_id)
        ).all()
        count = session.scalar(
            select(func.count(Prediction.id)).where(Prediction.model_version_id == version_id)
        )
        assert count == len({r.image_id for r in rows})  # one row per image, never two
        return {r.image_id: r.probs for r in rows}


def reviewed_cells(stack: Stack, project_id: int) -> list[tuple[Any, ...]]:
    with stack.factory() as session:
        return [
            tuple(row)
            for row in session.execute(
                select(
                    PatchLabel.image_id,
                    PatchLabel.row,
                    PatchLabel.col,
                    PatchLabel.label,
                    PatchLabel.reviewed_at,
                )
                .join(Image, Image.id == PatchLabel.image_id)
                .where(Image.project_id == project_id)
                .order_by(PatchLabel.image_id, PatchLabel.row, PatchLabel.col)
            )
        ]


def image_ids(stack: Stack, project_id: int) -> set[int]:
    with stack.factory() as session:
        return set(session.scalars(select(Image.id).where(Image.project_id == project_id)))


def test_killed_batch_prediction_stores_each_image_once(stack: Stack, tmp_path: Path) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=40, seed=13, reviewed=3)
        version = add_model_version(session, stack.store, tmp_path, survey.project_id)
        registry.promote(session, version, None)
        version_id = version.id
    reviewed_before = reviewed_cells(stack, survey.project_id)
    assert reviewed_before  # the project has reviewed cells to keep
    victim = stack.worker("predict-victim").wait_ready()
    try:
        job = submit(stack, survey.project_id, "predict", {"skip_existing": False})
        # The first batch of 16 is committed; the kill lands in a later one.
        wait_for(
            stack.factory,
            job.id,
            lambda j: j.state == "running" and j.stage == "predicting",
            60,
            worker=victim,
        )
        victim.kill()
    finally:
        victim.discard()
    assert_left_running(stack, job.id)
    partial = predictions_of(stack, version_id)
    assert 16 <= len(partial) < 40
    time.sleep(STALE_WAIT_S)

    second = stack.worker("predict-second").wait_ready()
    try:
        done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 60, worker=second)
    finally:
        second.discard()
    assert done.state == "succeeded", done.error
    assert done.attempts == 2 and (done.result or {})["failed"] == []
    stored = predictions_of(stack, version_id)
    assert set(stored) == image_ids(stack, survey.project_id)
    for probs in stored.values():  # every grid whole: rows x cols of full distributions
        assert len(probs) == ROWS and all(len(r) == COLS for r in probs), probs
        assert all(abs(sum(cell) - 1.0) < 1e-4 for r in probs for cell in r)
    assert reviewed_cells(stack, survey.project_id) == reviewed_before
