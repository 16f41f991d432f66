"""SIGKILL of a worker in the middle of training, with no other worker on the broker:
the job is never left running: with the solo pool the next worker to start queues it
again with the reason; with the prefork pool the message is given back and the job
completes."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from app.jobs import service as jobs
from app.jobs.models import Job
from tests.support.factories import make_project
from tests.support.worker import wait_for
from tests.worker.conftest import Stack
from tests.worker.test_reliability import (
    FINISHED,
    LONG_TRAINING,
    submit,
    training_started,
    versions_of,
)

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(200)]


def test_sigkill_mid_training_never_leaves_a_job_running(stack: Stack, tmp_path: Path) -> None:
    with stack.factory() as session:
        first = make_project(session, stack.store, tmp_path, images=4, seed=5)
        second = make_project(session, stack.store, tmp_path, images=4, seed=6, name="Second")

    # 1. The solo pool: the worker process itself dies mid-training.
    victim = stack.worker("victim").wait_ready()
    try:
        lost = submit(stack, first.project_id, "train_seafeats", LONG_TRAINING)
        wait_for(stack.factory, lost.id, training_started, 60, worker=victim)
        victim.kill()
    finally:
        victim.stop()
    with stack.factory() as session:
        row = session.get(Job, lost.id)
        assert row is not None and row.state == "running"  # what the kill left behind
    time.sleep(3.5)  # past SEAGRASS_JOB_STALE_AFTER_S=3

    # 2. The next worker to start queues it again with the reason (the API's reaper does
    # the same periodically; test_resume.py follows such a job to its end) ...
    pool = stack.worker("prefork", pool="prefork").wait_ready()
    try:
        again = wait_for(
            stack.factory,
            lost.id,
            lambda j: j.attempts == 2 or j.state != "running",
            30,
            worker=pool,
        )
        assert (again.state == "queued" and "stopped sending heartbeats" in again.message) or (
            again.attempts == 2
        ), again.message
        with stack.factory() as session:
            row = session.get(Job, lost.id)
            assert row is not None
            jobs.cancel_job(session, row)  # its 400 epochs would hold the one pool process
        reaped = wait_for(stack.factory, lost.id, lambda j: j.state in FINISHED, 30, worker=pool)
        assert reaped.state == "cancelled" and versions_of(stack, lost.id) == 0
        assert reaped.exclusive_key is None

        # 3. ... and with the prefork pool, a killed pool process gives its message back:
        # the job is re-delivered and completes.
        job = submit(
            stack,
            second.project_id,
            "train_seafeats",
            {**LONG_TRAINING, "epochs": 3, "batch_size": 2},
        )
        running = wait_for(stack.factory, job.id, training_started, 120, worker=pool)
        child = int(str(running.worker).rsplit(":", 1)[1])
        assert child != pool.process.pid
        os.kill(child, signal.SIGKILL)
        done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 120, worker=pool)
    finally:
        pool.discard()
    assert done.state == "succeeded", f"{done.error}\n{pool.text()[-3000:]}"
    assert done.attempts == 2
    assert versions_of(stack, job.id) == 1
