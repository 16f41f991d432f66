"""Hostile task payloads sent to a real worker process on Redis: a message with keys the
task does not take, a message that came to another kind's task, and a job row whose
inputs do not fit its kind's schema each fail the job with a clear reason, fast, instead
of leaving it queued for ever; a message naming no job is dropped and the worker goes on."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from app.jobs.models import Job
from app.projects.models import DEFAULT_CLASSES, Project
from tests.support.worker import WorkerProcess, wait_for
from tests.worker.conftest import Stack

pytestmark = [pytest.mark.redis, pytest.mark.timeout(180)]

FINISHED = ("succeeded", "failed", "cancelled")


def queued_job(stack: Stack, kind: str, inputs: dict[str, Any]) -> Job:
    """A job row as other code might have stored it, with no message sent."""
    with stack.factory() as session:
        project = Project(name="p", classes=list(DEFAULT_CLASSES), prompts={})
        session.add(project)
        session.flush()
        job = Job(project_id=project.id, kind=kind, inputs=inputs, celery_task_id=str(uuid.uuid4()))
        session.add(job)
        session.commit()
        return job


def failed_with(stack: Stack, worker: WorkerProcess, job: Job) -> str:
    done = wait_for(stack.factory, job.id, lambda j: j.state in FINISHED, 30, worker=worker)
    assert done.state == "failed", (done.state, done.error)
    assert done.error is not None and done.finished_at is not None
    return done.error


def raw_send(stack: Stack) -> Callable[..., Any]:
    """Celery's own send, which (unlike QueueClient) sends whatever it is given."""
    return stack.queue.celery.send_task


def test_malformed_messages_fail_their_job_with_the_reason(
    stack: Stack, worker: WorkerProcess, tmp_path: Path
) -> None:
    send = raw_send(stack)
    # Keys the task does not take (a payload smuggled beside the job id).
    extra = queued_job(stack, "export", {"format": "cells"})
    send(
        "seagrass.export",
        kwargs={"job_id": extra.id, "params": {"x": "y" * 100_000}},
        queue="cpu",
        task_id=str(uuid.uuid4()),
    )
    error = failed_with(stack, worker, extra)
    assert "malformed" in error and "message.params" in error
    # A job id of the wrong type is refused, not coerced.
    typed = queued_job(stack, "export", {"format": "cells"})
    send("seagrass.export", kwargs={"job_id": str(typed.id)}, queue="cpu")
    deadline = time.monotonic() + 30
    while "message rejected for job '" not in worker.text():
        assert time.monotonic() < deadline, worker.text()[-2000:]
        time.sleep(0.1)
    # A message for another kind's task: the job is an export, the message says predict.
    crossed = queued_job(stack, "export", {"format": "cells"})
    send("seagrass.predict", kwargs={"job_id": crossed.id}, queue="inference")
    assert "of kind export, but its task message came to seagrass.predict" in failed_with(
        stack, worker, crossed
    )


def test_inputs_outside_the_kinds_schema_fail_the_job_before_it_runs(
    stack: Stack, worker: WorkerProcess
) -> None:
    huge = queued_job(stack, "export", {"format": "cells", "options": {"x": "y" * 1_000_000}})
    stack.queue.send("seagrass.export", {"job_id": huge.id}, str(huge.celery_task_id))
    error = failed_with(stack, worker, huge)
    assert error.startswith("params.options.x: unknown parameter"), error
    long_name = queued_job(stack, "export", {"format": "c" * 5000})
    stack.queue.send("seagrass.export", {"job_id": long_name.id}, str(long_name.celery_task_id))
    assert "at most 40 characters" in failed_with(stack, worker, long_name)
    with stack.factory() as session:
        row = session.get(Job, huge.id)
        # Running it again cannot help: the UI offers no Retry.
        assert row is not None and row.result == {"retryable": False}
    # The worker is still serving: a good job after the bad ones runs.
    good = queued_job(stack, "export", {"format": "cells"})
    stack.queue.send("seagrass.export", {"job_id": good.id}, str(good.celery_task_id))
    done = wait_for(stack.factory, good.id, lambda j: j.state in FINISHED, 60, worker=worker)
    assert done.state == "succeeded", done.error
