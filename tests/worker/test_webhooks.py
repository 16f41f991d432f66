"""Webhook deliveries through a real worker process on the Redis broker: a signed
delivery, a retry after a failure (a Celery retry with its countdown), a hook paused
after failing, and an export job whose ``export.ready`` arrives after it succeeded."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.config import Settings
from app.flows import notify
from app.jobs import service as jobs
from app.jobs.models import Job
from app.webhooks import service
from app.webhooks.models import Webhook, WebhookDelivery, WebhookEvent
from app.webhooks.schemas import WebhookCreate
from app.worker_cli import start_embedded_worker, stop_embedded_worker
from tests.support.factories import make_project
from tests.support.receiver import Receiver, running_receiver
from tests.support.worker import WorkerProcess, worker_env
from tests.worker.conftest import Stack, make_stack

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(180)]


@pytest.fixture(scope="module")
def hook_worker(stack: Stack) -> Iterator[WorkerProcess]:
    process = stack.worker(
        "webhooks",
        SEAGRASS_WEBHOOK_RETRY_BASE_S="0.3",
        SEAGRASS_WEBHOOK_MAX_ATTEMPTS="2",
        SEAGRASS_WEBHOOK_PAUSE_AFTER_FAILURES="1",
        SEAGRASS_WEBHOOK_TIMEOUT_S="2",
        SEAGRASS_WEBHOOK_JOB_POLL_S="0.2",
    ).wait_ready()
    yield process
    process.discard()


@pytest.fixture(scope="module")
def project_id(stack: Stack, tmp_path_factory: pytest.TempPathFactory) -> int:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path_factory.mktemp("hooks"), images=2)
        return survey.project_id


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    with running_receiver() as server:
        yield server


def _hook(
    stack: Stack, project_id: int, url: str, event: str = "model.promoted"
) -> tuple[int, str]:
    with stack.factory() as session:
        body = WebhookCreate.model_validate({"url": url, "events": [event]})
        hook = service.create_hook(session, project_id, body, None, 10)
        session.commit()
        return hook.id, hook.secret


def _ping(stack: Stack, hook_id: int) -> int:
    with stack.factory() as session:
        hook = session.get(Webhook, hook_id)
        assert hook is not None
        return notify.send_test(session, hook, stack.queue.settings, stack.queue).id


def _finished(stack: Stack, delivery_id: int, worker: WorkerProcess) -> WebhookDelivery:
    deadline = time.monotonic() + 60
    while True:
        with stack.factory() as session:
            delivery = session.get(WebhookDelivery, delivery_id)
            assert delivery is not None
            if delivery.status in ("succeeded", "failed", "skipped"):
                return delivery
        assert time.monotonic() < deadline, worker.text()[-3000:]
        time.sleep(0.05)


def test_the_worker_delivers_a_signed_event(
    stack: Stack, hook_worker: WorkerProcess, project_id: int, receiver: Receiver
) -> None:
    hook_id, secret = _hook(stack, project_id, receiver.url("/ok"))
    delivery_id = _ping(stack, hook_id)
    delivery = _finished(stack, delivery_id, hook_worker)
    assert (delivery.status, delivery.attempts, delivery.response_status) == ("succeeded", 1, 200)
    [got] = receiver.requests("/ok")
    assert got.signed_with(secret)
    assert got.headers["x-seagrass-event"] == "ping"
    assert json.loads(got.body)["data"]["webhook_id"] == hook_id


def test_a_failed_attempt_is_retried_after_the_backoff(
    stack: Stack, hook_worker: WorkerProcess, project_id: int, receiver: Receiver
) -> None:
    hook_id, secret = _hook(stack, project_id, receiver.url("/flaky"))
    delivery = _finished(stack, _ping(stack, hook_id), hook_worker)
    assert (delivery.status, delivery.attempts) == ("succeeded", 2)
    first, second = receiver.requests("/flaky")
    assert second.at - first.at >= 0.3, "the retry waited for its countdown"
    assert first.body == second.body and second.signed_with(secret)


def test_a_hook_that_fails_every_attempt_is_paused(
    stack: Stack, hook_worker: WorkerProcess, project_id: int, receiver: Receiver
) -> None:
    hook_id, _ = _hook(stack, project_id, receiver.url("/fail"))
    delivery = _finished(stack, _ping(stack, hook_id), hook_worker)
    assert (delivery.status, delivery.attempts, delivery.error) == (
        "failed",
        2,
        "answered HTTP 500",
    )
    with stack.factory() as session:
        hook = session.get(Webhook, hook_id)
        assert hook is not None and not hook.active
        assert hook.paused_reason is not None and "answered HTTP 500" in hook.paused_reason
        told = service.subscribed_hooks(session, project_id, WebhookEvent.model_promoted)
        assert hook_id not in [h.id for h in told]


def test_an_export_job_announces_its_file_after_it_succeeded(
    stack: Stack, hook_worker: WorkerProcess, project_id: int, receiver: Receiver
) -> None:
    _, secret = _hook(stack, project_id, receiver.url("/ok"), "export.ready")
    with stack.factory() as session:
        job = jobs.submit_job(
            session,
            stack.queue,
            project_id=project_id,
            kind="export",
            inputs={"format": "cells"},
            user_id=None,
        )
    [got] = receiver.wait_for("/ok", timeout_s=90)
    assert got.signed_with(secret)
    body = json.loads(got.body)
    assert body["event"] == "export.ready" and body["data"]["job_id"] == job.id
    with stack.factory() as session:
        done = session.get(Job, job.id)
        assert done is not None and done.state == "succeeded" and done.finished_at is not None
        assert done.finished_at.timestamp() <= got.at, "sent only once the job had succeeded"
        assert body["links"]["file"].endswith(f"/jobs/{job.id}/file")


def test_the_embedded_worker_of_serve_delivers_too(
    tmp_path: Path,
    tiny_clip: tuple[Path, Path],
    monkeypatch: pytest.MonkeyPatch,
    receiver: Receiver,
) -> None:
    """``seagrass serve`` alone (no Redis): its embedded worker takes the delivery."""
    solo = make_stack(tmp_path / "solo", "", tiny_clip)
    for key, value in worker_env(solo.database_url, solo.storage_dir, "", solo.broker_dir).items():
        monkeypatch.setenv(key, value)
    process = start_embedded_worker(
        Settings(broker_url="", broker_dir=solo.broker_dir, worker_torch_threads=1),
        limit_api_threads=False,
    )
    assert process is not None
    try:
        with solo.factory() as session:
            pid = make_project(session, solo.store, tmp_path / "photos", images=1).project_id
        hook_id, secret = _hook(solo, pid, receiver.url("/ok"))
        _ping(solo, hook_id)
        [got] = receiver.wait_for("/ok", timeout_s=60)
        assert got.signed_with(secret)
    finally:
        stop_embedded_worker(process, timeout_s=5)
