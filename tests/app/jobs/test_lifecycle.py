"""The worker-side job lifecycle (``run_job``) and the reaper, in process, on both
databases: success with progress, failures, cancellation, re-delivery, reaping."""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import utcnow
from app.jobs import reaper, runner
from app.jobs import service as jobs
from app.jobs.models import Job
from app.modelversions.models import ModelVersion
from app.projects.models import DEFAULT_CLASSES, Project
from app.queue import QueueUnavailable
from ml.errors import SeagrassError
from ml.training.progress import Progress

SETTINGS = Settings(job_heartbeat_s=0.05, job_stale_after_s=30, job_max_attempts=2)


def new_job(factory: sessionmaker[Session], kind: str = "train_seafeats", **values: Any) -> int:
    with factory() as session:
        project = Project(name="p", classes=list(DEFAULT_CLASSES), prompts={})
        session.add(project)
        session.flush()
        job = Job(
            project_id=project.id,
            kind=kind,
            inputs={},
            exclusive_key=jobs.exclusive_key(project.id, kind),
            **values,
        )
        session.add(job)
        session.commit()
        return job.id


def get(factory: sessionmaker[Session], job_id: int) -> Job:
    with factory() as session:
        job = session.get(Job, job_id)
        assert job is not None
        return job


def test_success_records_progress_result_and_frees_the_slot(factory: sessionmaker[Session]) -> None:
    job_id = new_job(factory)
    seen: list[float] = []

    def work(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        assert job.state == "running" and job.attempts == 1
        handle.report(0.25, "training", "epoch 1", force=True)
        seen.append(get(factory, job_id).progress)
        handle.report(0.75, "training", "epoch 2", force=True)
        seen.append(get(factory, job_id).progress)
        assert get(factory, job_id).eta_at is not None
        return {"answer": 42}

    assert runner.run_job(factory, job_id, work, SETTINGS) == "succeeded"
    job = get(factory, job_id)
    assert seen == [0.25, 0.75]
    assert job.state == "succeeded" and job.progress == 1.0 and job.result == {"answer": 42}
    assert job.started_at and job.finished_at and job.heartbeat_at and job.exclusive_key is None
    # A second delivery of a finished job does nothing.
    assert runner.run_job(factory, job_id, work, SETTINGS) == "skipped"


def test_failures_keep_the_reason(factory: sessionmaker[Session]) -> None:
    def user_error(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        raise SeagrassError("the project has no labelled images")

    def crash(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        raise ValueError("boom")

    first, second = new_job(factory), new_job(factory, kind="predict")
    assert runner.run_job(factory, first, user_error, SETTINGS) == "failed"
    assert get(factory, first).error == "the project has no labelled images"
    assert runner.run_job(factory, second, crash, SETTINGS) == "failed"
    assert get(factory, second).error == "ValueError: boom"


def test_cancel_flag_stops_the_job_and_discards_its_rows(factory: sessionmaker[Session]) -> None:
    from app.flows.training_data import training_progress

    job_id = new_job(factory)

    def train(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        session.add(ModelVersion(project_id=job.project_id, kind="seafeats", classes=[]))
        callback = training_progress(handle)
        for step in range(100):
            if step == 3:
                with factory() as other:
                    row = other.get(Job, job_id)
                    assert row is not None
                    jobs.cancel_job(other, row)
            callback(
                Progress(
                    stage="seafeats", epoch=0, epochs=1, step=step, steps=100, fraction=step / 100
                )
            )
        raise AssertionError("training went on after cancellation")

    assert runner.run_job(factory, job_id, train, SETTINGS) == "cancelled"
    job = get(factory, job_id)
    assert job.state == "cancelled" and job.exclusive_key is None
    with factory() as session:
        assert session.scalar(select(func.count(ModelVersion.id))) == 0


def test_cancelled_before_start_never_runs(factory: sessionmaker[Session]) -> None:
    job_id = new_job(factory, cancel_requested=True)

    def never(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        raise AssertionError("ran")

    assert runner.run_job(factory, job_id, never, SETTINGS) == "skipped"
    assert get(factory, job_id).state == "cancelled"


def test_redelivery_after_worker_loss_is_bounded(factory: sessionmaker[Session]) -> None:
    job_id = new_job(factory, state="running", attempts=1)

    def ok(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        return {}

    assert runner.run_job(factory, job_id, ok, SETTINGS) == "succeeded"
    assert get(factory, job_id).attempts == 2
    lost_twice = new_job(factory, kind="predict", state="running", attempts=2)
    assert runner.run_job(factory, lost_twice, ok, SETTINGS) == "skipped"
    job = get(factory, lost_twice)
    assert job.state == "failed" and "lost 2 times" in (job.error or "")


def test_reaper_fails_only_stale_running_jobs(factory: sessionmaker[Session]) -> None:
    old = utcnow() - dt.timedelta(minutes=10)
    stale = new_job(factory, state="running", heartbeat_at=old, started_at=old, worker="host:123")
    fresh = new_job(factory, kind="predict", state="running", heartbeat_at=utcnow())
    queued = new_job(factory, kind="export", created_at=old)
    with factory() as session:
        assert reaper.reap_stale_jobs(session, 60) == [stale]
    job = get(factory, stale)
    assert (
        job.state == "failed"
        and "host:123" in (job.error or "")
        and "heartbeats" in (job.error or "")
    )
    assert job.exclusive_key is None and job.finished_at is not None
    assert get(factory, fresh).state == "running" and get(factory, queued).state == "queued"


class RecordingQueue:
    """Stands in for the queue client: records what the reaper sends, or is down."""

    def __init__(self, down: bool = False) -> None:
        self.sent: list[tuple[str, dict[str, Any], str]] = []
        self.down = down

    def send(self, task_name: str, kwargs: dict[str, Any], task_id: str) -> str:
        if self.down:
            raise QueueUnavailable("the job queue (broker) is not reachable")
        self.sent.append((task_name, kwargs, task_id))
        return task_id


def test_reaper_queues_a_lost_job_again_until_its_attempts_run_out(
    factory: sessionmaker[Session],
) -> None:
    old = utcnow() - dt.timedelta(minutes=10)
    lost_once = new_job(
        factory, state="running", heartbeat_at=old, attempts=1, worker="h:1", celery_task_id="t-1"
    )
    lost_twice = new_job(
        factory, kind="predict", state="running", heartbeat_at=old, attempts=2, worker="h:2"
    )
    queue = RecordingQueue()
    with factory() as session:
        reaped = reaper.reap_stale_jobs(session, 60, queue=queue, max_attempts=2)  # type: ignore[arg-type]
    assert sorted(reaped) == sorted([lost_once, lost_twice])
    again = get(factory, lost_once)
    assert again.state == "queued" and again.exclusive_key is not None  # keeps its slot
    assert "queued again (attempt 2 of 2" in again.message and again.finished_at is None
    # Under a new task id: the lost worker's message, handed back late, is dropped.
    assert queue.sent == [("seagrass.train_seafeats", {"job_id": lost_once}, again.celery_task_id)]
    assert again.celery_task_id not in (None, "t-1")
    assert (
        runner.run_job(factory, lost_once, lambda s, j, h: {}, SETTINGS, task_id="t-1") == "skipped"
    )
    assert get(factory, lost_once).state == "queued"
    given_up = get(factory, lost_twice)
    assert given_up.state == "failed" and "2 times; giving up" in (given_up.error or "")
    # The queued job runs as its next attempt.
    task_id = again.celery_task_id
    assert (
        runner.run_job(factory, lost_once, lambda s, j, h: {}, SETTINGS, task_id=task_id)
        == "succeeded"
    )
    assert get(factory, lost_once).attempts == 2


def test_reaper_fails_what_it_cannot_queue_and_never_queues_a_chain_step(
    factory: sessionmaker[Session],
) -> None:
    old = utcnow() - dt.timedelta(minutes=10)
    unsent = new_job(factory, kind="export", state="running", heartbeat_at=old, worker="h:3")
    with factory() as session:
        reaper.reap_stale_jobs(session, 60, queue=RecordingQueue(down=True), max_attempts=2)  # type: ignore[arg-type]
    failed = get(factory, unsent)
    assert failed.state == "failed" and "not queued again" in (failed.error or "")
    assert failed.exclusive_key is None
    recorder = RecordingQueue()
    chain = new_job(factory, kind="train", state="running", heartbeat_at=old, worker="h:5")
    step = new_job(factory, kind="predict", state="running", heartbeat_at=old, worker="h:5")
    with factory() as session:
        reaper.reap_stale_jobs(session, 60, queue=recorder, max_attempts=2)  # type: ignore[arg-type]
    assert [sent[1]["job_id"] for sent in recorder.sent] == [chain]
    lost_step = get(factory, step)
    assert lost_step.state == "failed" and "Train chain restarts" in (lost_step.error or "")


def test_a_reaped_job_keeps_its_failure_when_the_worker_comes_back(
    factory: sessionmaker[Session],
) -> None:
    job_id = new_job(factory)

    def slow(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        session.add(ModelVersion(project_id=job.project_id, kind="seafeats", classes=[]))
        with factory() as other:
            future = utcnow() + dt.timedelta(hours=1)
            assert reaper.reap_stale_jobs(other, 1, now=future) == [job_id]
        return {"late": True}

    assert runner.run_job(factory, job_id, slow, SETTINGS) == "discarded"
    job = get(factory, job_id)
    assert job.state == "failed" and job.result is None
    with factory() as session:
        assert session.scalar(select(func.count(ModelVersion.id))) == 0


def test_heartbeat_thread_keeps_the_job_alive(
    factory: sessionmaker[Session], tmp_path: Path
) -> None:
    import time

    job_id = new_job(factory)
    beats: list[dt.datetime] = []

    def wait(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        for _ in range(3):
            time.sleep(0.2)
            beat = get(factory, job_id).heartbeat_at
            assert beat is not None
            beats.append(beat)
        return {}

    assert runner.run_job(factory, job_id, wait, SETTINGS) == "succeeded"
    assert beats == sorted(beats) and beats[0] < beats[-1]


def test_eta_follows_measured_step_times_not_the_set_up(
    factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A job that spends long decoding before its first step: from the end of the first
    epoch on, the ETA is within 30 % of the time the rest really takes (timing the whole
    job instead would count the decoding in every step's rate)."""
    from app.flows.training_data import training_progress

    job_id = new_job(factory)
    clock = [1000.0]
    monkeypatch.setattr(runner.time, "monotonic", lambda: clock[0])
    epochs, steps, step_s, set_up_s, store_s = 10, 6, 1.5, 40.0, 2.0
    errors: list[float] = []

    def work(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        handle.report(0.0, "preparing data", force=True)
        progress = training_progress(handle)
        # The trainer's set-up reports its own 0-1 (decoding each image) before the first
        # epoch, as the real trainers do.
        for image in range(1, 9):
            clock[0] += set_up_s / 8
            progress(Progress("load", 0, 1, image, 8, image / 8, message=f"loaded {image}/8"))
        total_left = epochs * steps * step_s + store_s
        for epoch in range(epochs):
            for step in range(1, steps + 1):
                clock[0] += step_s
                total_left -= step_s
                fraction = (epoch + step / steps) / epochs
                progress(Progress("training", epoch, epochs, step, steps, fraction))
                if step < steps or epoch == epochs - 1:
                    continue
                # The end of each epoch but the last, when a person glances at the ETA.
                eta_at = get(factory, job_id).eta_at
                assert eta_at is not None
                shown = (eta_at.replace(tzinfo=dt.UTC) - utcnow()).total_seconds()
                errors.append(abs(shown - total_left) / total_left)
        handle.report(0.99, "registering model", force=True)
        clock[0] += store_s
        return {}

    assert runner.run_job(factory, job_id, work, SETTINGS) == "succeeded"
    assert errors and max(errors) < 0.30, errors


def test_cancelling_a_job_a_worker_has_just_started_asks_it_to_stop(
    factory: sessionmaker[Session],
) -> None:
    job_id = new_job(factory)
    with factory() as caller:
        seen = caller.get(Job, job_id)
        assert seen is not None and seen.state == "queued"
        caller.commit()
        with factory() as worker:  # a worker takes the job after the caller read it
            started = worker.get(Job, job_id)
            assert started is not None
            started.state = "running"
            worker.commit()
        jobs.cancel_job(caller, seen)
        # Not written over as "cancelled" while it runs: it is asked to stop instead.
        assert seen.state == "running" and seen.cancel_requested
    with factory() as session:
        row = session.get(Job, job_id)
        assert row is not None and row.state == "running" and row.cancel_requested
        assert row.message == "cancelling"


def test_cancelling_a_queued_job_ends_it_at_once(factory: sessionmaker[Session]) -> None:
    job_id = new_job(factory)
    with factory() as session:
        job = session.get(Job, job_id)
        assert job is not None
        jobs.cancel_job(session, job)
    with factory() as session:
        row = session.get(Job, job_id)
        assert row is not None and row.state == "cancelled" and row.exclusive_key is None
        assert row.message == "cancelled before it started"
