"""One task per job kind, made from the job-kind registry (``app.jobs.kinds``): its
name, its runner and what follows it. A task's message holds only the job id; the job
row holds the inputs, and ``app.jobs.runner.run_task`` checks the message, runs the
lifecycle (running, heartbeat, progress, cancellation, final state) and the follow-up.
Late acknowledgement and reject-on-worker-loss are set in ``app.queue.celery_config``."""

from __future__ import annotations

from typing import Any

from celery import Task

from app.jobs.kinds import JOB_KINDS, JobKindSpec
from app.jobs.runner import follow_up_of, run_task, runner_of
from worker.celery_app import app, session_factory, settings


def _task(spec: JobKindSpec) -> Task:
    # Resolved now, so a registry entry naming missing code stops the worker at start.
    runner_of(spec), follow_up_of(spec)

    def run(self: Task, *args: Any, **kwargs: Any) -> str:
        task_id = getattr(self.request, "id", None)
        return run_task(session_factory(), settings, spec, args, kwargs, task_id)

    run.__name__ = run.__qualname__ = spec.name
    run.__doc__ = f"The {spec.title} job."
    return app.task(name=spec.task_name, bind=True)(run)


TASKS: dict[str, Task] = {name: _task(spec) for name, spec in JOB_KINDS.items()}
