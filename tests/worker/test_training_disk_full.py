"""A training whose disk fills up fails with the reason, keeps no model (no version row,
no bundle in the store or on the scratch disk), and the same training succeeds once
there is room again. A real worker process, its scratch folder on a small tmpfs."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import func, select

from app.jobs import service as jobs
from app.jobs.models import Job
from app.modelversions.models import ModelVersion
from tests.support.factories import make_project
from tests.support.small_disk import small_disk
from tests.support.worker import wait_for
from tests.worker.conftest import Stack

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(300)]

# Room for the training images, not for the bundle (EfficientNet-Lite0: about 13 MB).
SCRATCH_SIZE = "3m"
TRAIN = {"epochs": 1, "patch_size": 32, "batch_size": 3, "init": "random"}


def _train(stack: Stack, project_id: int) -> Job:
    with stack.factory() as session:
        return jobs.submit_job(
            session,
            stack.queue,
            project_id=project_id,
            kind="train_seafeats",
            inputs=TRAIN,
            user_id=None,
        )


def _versions(stack: Stack) -> int:
    with stack.factory() as session:
        return int(session.scalar(select(func.count(ModelVersion.id))) or 0)


def test_training_on_a_full_disk_fails_with_the_reason_and_recovers(
    stack: Stack, tmp_path: Path
) -> None:
    with small_disk(tmp_path / "scratch", SCRATCH_SIZE) as disk:
        worker = stack.worker("full-disk", SEAGRASS_SCRATCH_DIR=str(disk.path)).wait_ready()
        try:
            with stack.factory() as session:
                survey = make_project(session, stack.store, tmp_path, images=4)
            stored = set(stack.store.iter_keys())
            job = _train(stack, survey.project_id)
            done = wait_for(
                stack.factory,
                job.id,
                lambda j: j.state in ("succeeded", "failed"),
                180,
                worker=worker,
            )
            assert done.state == "failed", worker.text()[-3000:]
            assert done.error is not None and "no space left on the disk" in done.error
            assert "free some space" in done.error and str(disk.path) not in done.error
            assert _versions(stack) == 0
            assert set(stack.store.iter_keys()) == stored  # no bundle in the store
            assert disk.files() == []  # nor a partial one (or the job folder) on the disk

            disk.resize("256m")  # room again
            again = wait_for(
                stack.factory,
                _train(stack, survey.project_id).id,
                lambda j: j.state in ("succeeded", "failed"),
                180,
                worker=worker,
            )
            assert again.state == "succeeded", again.error
            assert _versions(stack) == 1
        finally:
            worker.discard()
