"""SIGKILL of a worker in the middle of training, with no other worker on the broker:
the job is never left running: with the solo pool the next worker to start reaps it
with the reason; with the prefork pool the message is given back and the job completes."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from app.jobs.models import Job
from tests.worker.conftest import Stack
from tests.worker.helpers import make_project, wait_for
from tests.worker.test_reliability import (
    FINISHED,
    LONG_TRAINING,
    submit,
    training_started,
    versions_of,
)

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(120)]


def test_sigkill_of_a_solo_worker_ends_failed_with_the_reason(stack: Stack, tmp_path: Path) -> None:
    victim = stack.worker("victim").wait_ready()
    try:
        with stack.factory() as session:
            survey = make_project(session, stack.store, tmp_path, images=4, seed=5)
        job = submit(stack, survey.project_id, "train_seafeats", LONG_TRAINING)
        wait_for(stack.factory, job.id, training_started, 60, worker=victim)
        victim.kill()
        with stack.factory() as session:
            row = session.get(Job, job.id)
            assert row is not None and row.state == "running"  # what the kill left behind
        time.sleep(3.5)  # past SEAGRASS_JOB_STALE_AFTER_S=3
        # A worker starting up reaps it (the API process's reaper does the same periodically).
        successor = stack.worker("successor").wait_ready()
        try:
            done = wait_for(
                stack.factory, job.id, lambda j: j.state in FINISHED, 30, worker=successor
            )
        finally:
            successor.stop()
    finally:
        victim.stop()
    assert done.state == "failed"
    assert done.error is not None and "stopped sending heartbeats" in done.error
    assert done.finished_at is not None and versions_of(stack, job.id) == 0
    with stack.factory() as session:
        row = session.get(Job, job.id)
        assert row is not None and row.exclusive_key is None


def test_sigkill_of_a_pool_process_is_redelivered_and_completes(
    stack: Stack, tmp_path: Path
) -> None:
    pool = stack.worker("prefork", pool="prefork").wait_ready()
    try:
        with stack.factory() as session:
            survey = make_project(session, stack.store, tmp_path, images=4, seed=6)
        job = submit(
            stack,
            survey.project_id,
            "train_seafeats",
            {**LONG_TRAINING, "epochs": 3, "batch_size": 2},
        )
        running = wait_for(stack.factory, job.id, training_started, 60, worker=pool)
        child = int(str(running.worker).rsplit(":", 1)[1])
        assert child != pool.process.pid
        os.kill(child, signal.SIGKILL)
        done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 120, worker=pool)
    finally:
        pool.stop()
    assert done.state == "succeeded", f"{done.error}\n{pool.text()[-3000:]}"
    assert done.attempts == 2
    assert versions_of(stack, job.id) == 1
