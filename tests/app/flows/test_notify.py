"""The events the flows raise: an export ready, images predicted, a training's outcome
(success and failure), a promotion by hand or after a training; links under the public
URL; only active hooks that asked for the event; never an error for what raised it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from sqlalchemy import select

from app.config import Settings, get_settings
from app.flows import exporting, notify, predicting
from app.flows.after_training import on_training_succeeded
from app.jobs import service as jobs
from app.jobs.models import Job
from app.jobs.runner import run_job
from app.modelversions import service as registry
from app.queue import QueueClient, get_queue_client
from app.webhooks import service
from app.webhooks.models import Webhook, WebhookDelivery, WebhookEvent
from app.webhooks.schemas import WebhookCreate
from tests.app.conftest import JobsEnv
from tests.app.flows.conftest import PUBLIC
from tests.support.factories import add_model_version
from tests.support.receiver import running_receiver


def _hook(env: JobsEnv, *events: str, url: str = "http://127.0.0.1:9/in") -> int:
    with env.api.app.state.sessionmaker() as session:
        body = WebhookCreate.model_validate({"url": url, "events": list(events)})
        hook = service.create_hook(session, env.survey.project_id, body, None, 10)
        session.commit()
        return hook.id


def _sent(env: JobsEnv, hook_id: int) -> list[dict[str, Any]]:
    """The bodies queued for ``hook_id``, oldest first."""
    with env.api.app.state.sessionmaker() as session:
        rows = session.scalars(
            select(WebhookDelivery)
            .where(WebhookDelivery.webhook_id == hook_id)
            .order_by(WebhookDelivery.id)
        )
        return [json.loads(row.body) for row in rows]


def _queue(env: JobsEnv) -> QueueClient:
    queue: QueueClient = env.api.app.state.queue
    return queue


def test_an_export_tells_its_hooks_once_the_job_succeeded(env: JobsEnv, settings: Settings) -> None:
    wanted = _hook(env, "export.ready")
    other = _hook(env, "training.finished")
    factory = env.api.app.state.sessionmaker
    with factory() as session:
        job = jobs.create_job(
            session,
            project_id=env.survey.project_id,
            kind="export",
            inputs={"format": "cells"},
            user_id=None,
        )
        session.commit()
    assert run_job(factory, job.id, exporting.run_export, get_settings()) == "succeeded"
    [body] = _sent(env, wanted)
    assert _sent(env, other) == []
    assert body["event"] == "export.ready" and body["project_id"] == env.survey.project_id
    assert body["data"]["job_id"] == job.id and body["data"]["format"] == "cells"
    api = f"{PUBLIC}/api/v1/projects/{env.survey.project_id}"
    assert body["links"]["file"] == f"{api}/jobs/{job.id}/file"
    assert body["links"]["project"] == f"{PUBLIC}/#/p/{env.survey.project_id}/gallery"
    # One task message per delivery (beside nothing else: an export queues no more jobs).
    assert len(env.messages()) == 1
    with running_receiver() as receiver, factory() as session:
        hook = session.get(Webhook, wanted)
        assert hook is not None
        hook.url = receiver.url("/ok")
        session.commit()
        [delivery_id] = session.scalars(select(WebhookDelivery.id))
        assert notify.deliver(factory, delivery_id, settings) is None
        [got] = receiver.requests()
        assert json.loads(got.body)["links"]["file"].endswith(f"/jobs/{job.id}/file")


def test_predicted_images_are_announced_with_their_counts(
    env: JobsEnv, settings: Settings, tmp_path: Path
) -> None:
    hook_id = _hook(env, "images.predicted")
    factory = env.api.app.state.sessionmaker
    with factory() as session:
        version = add_model_version(
            session, env.api.app.state.storage, tmp_path, env.survey.project_id
        )
        job = jobs.create_job(
            session,
            project_id=env.survey.project_id,
            kind="predict",
            inputs=predicting.predict_inputs(version.id, None),
            user_id=None,
        )
        session.commit()
    assert run_job(factory, job.id, predicting.run_predict, get_settings()) == "succeeded"
    [body] = _sent(env, hook_id)
    assert body["event"] == "images.predicted"
    assert body["data"] == {
        "job_id": job.id,
        "model_version_id": version.id,
        "predicted": len(env.survey.image_ids),
        "skipped_existing": 0,
        "cannot_map": 0,
        "failed": 0,
    }


def _training(env: JobsEnv, state: str, result: dict[str, Any] | None, error: str = "") -> int:
    with env.api.app.state.sessionmaker() as session:
        job = Job(
            project_id=env.survey.project_id,
            kind="train_seafeats",
            state=state,
            inputs={},
            result=result,
            error=error or None,
        )
        session.add(job)
        session.commit()
        return job.id


def test_a_failed_training_tells_its_outcome(env: JobsEnv) -> None:
    hook_id = _hook(env, "training.finished", "model.promoted")
    job_id = _training(env, "failed", None, "RuntimeError: out of memory")
    assert (
        on_training_succeeded(env.api.app.state.sessionmaker, job_id, get_settings(), _queue(env))
        is None
    )
    [body] = _sent(env, hook_id)
    assert body["event"] == "training.finished"
    assert body["data"]["state"] == "failed" and body["data"]["decision"] is None
    assert body["data"]["error"] == "RuntimeError: out of memory"
    assert body["links"]["job"].endswith(f"/jobs/{job_id}")


def test_a_first_model_is_promoted_and_both_events_are_sent(env: JobsEnv, tmp_path: Path) -> None:
    both = _hook(env, "training.finished", "model.promoted")
    promotions = _hook(env, "model.promoted")
    factory = env.api.app.state.sessionmaker
    with factory() as session:
        version = add_model_version(
            session, env.api.app.state.storage, tmp_path, env.survey.project_id
        )
    job_id = _training(env, "succeeded", {"model_version_id": version.id})
    evaluation = on_training_succeeded(factory, job_id, get_settings(), _queue(env))
    assert evaluation is not None and evaluation["decision"] == "promoted"
    finished, promoted = _sent(env, both)
    assert finished["event"] == "training.finished"
    assert finished["data"]["decision"] == "promoted" and finished["data"]["state"] == "succeeded"
    assert finished["data"]["model_version_id"] == version.id
    assert promoted["event"] == "model.promoted"
    assert promoted["data"]["how"] == "automatically"
    assert promoted["links"]["model_version"] == (
        f"{PUBLIC}/api/v1/projects/{env.survey.project_id}/models/{version.id}"
    )
    assert [b["event"] for b in _sent(env, promotions)] == ["model.promoted"]


def test_a_promotion_by_hand_is_announced(env: JobsEnv, tmp_path: Path) -> None:
    hook_id = _hook(env, "model.promoted")
    with env.api.app.state.sessionmaker() as session:
        version = add_model_version(
            session, env.api.app.state.storage, tmp_path, env.survey.project_id
        )
    response = env.api.client.post(f"{env.base}/models/{version.id}/promote", headers=env.owner)
    assert response.status_code == 200, response.text
    [body] = _sent(env, hook_id)
    assert body["data"]["how"] == "by hand" and body["data"]["model_version_id"] == version.id
    assert body["data"]["user_id"] == env.api.users["owner@example.org"]


def test_paused_hooks_are_not_told_and_a_dead_broker_breaks_nothing(
    env: JobsEnv, tmp_path: Path
) -> None:
    paused = _hook(env, "model.promoted")
    active = [_hook(env, "model.promoted") for _ in range(3)]
    factory = env.api.app.state.sessionmaker
    with factory() as session:
        hook = session.get(Webhook, paused)
        assert hook is not None
        hook.active = False
        session.commit()
        version = add_model_version(
            session, env.api.app.state.storage, tmp_path, env.survey.project_id
        )
        registry.promote(session, version, None)
        dead = get_queue_client(
            Settings(broker_url="redis://127.0.0.1:1/0", broker_connect_timeout_s=0.2)
        )
        started = time.monotonic()
        ids = notify.model_promoted(session, version, "by hand", None, get_settings(), dead)
        # The broker's timeout is waited out once, not once per hook.
        assert time.monotonic() - started < 2 * 0.2 + 0.5
    assert len(ids) == 3 and _sent(env, paused) == []
    with factory() as session:
        for delivery_id, hook_id in zip(ids, active, strict=True):
            delivery = session.get(WebhookDelivery, delivery_id)
            assert delivery is not None and delivery.webhook_id == hook_id
            assert delivery.status == "skipped" and delivery.error.startswith("not queued")


def test_an_event_with_no_hooks_queues_nothing(env: JobsEnv) -> None:
    with env.api.app.state.sessionmaker() as session:
        found = notify.links(env.survey.project_id, get_settings())
        assert (
            notify.notify(
                session, env.survey.project_id, WebhookEvent.ping, {}, found, get_settings()
            )
            == []
        )
    assert env.messages() == []


def test_a_rollback_is_announced_as_a_promotion(env: JobsEnv, tmp_path: Path) -> None:
    hook_id = _hook(env, "model.promoted")
    store = env.api.app.state.storage
    with env.api.app.state.sessionmaker() as session:
        first = add_model_version(session, store, tmp_path, env.survey.project_id, seed=1)
        registry.promote(session, first, None)
        second = add_model_version(session, store, tmp_path, env.survey.project_id, seed=2)
        registry.promote(session, second, None)
    response = env.api.client.post(
        f"{env.base}/models/rollback", json={"kind": "seafeats"}, headers=env.owner
    )
    assert response.status_code == 200, response.text
    [body] = _sent(env, hook_id)
    assert body["data"]["how"] == "rollback" and body["data"]["model_version_id"] == first.id
