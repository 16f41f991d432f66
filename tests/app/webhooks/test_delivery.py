"""Webhook deliveries against a real local HTTP server: signed success, failure with
retries and backoff, pausing after failures in a row, a slow receiver past the timeout,
a redirect to another host (not followed), and events that wait for their job."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.flows import notify
from app.jobs.models import Job
from app.webhooks import service
from app.webhooks.models import Webhook, WebhookDelivery, WebhookEvent
from app.webhooks.schemas import WebhookCreate
from tests.app.conftest import Api
from tests.support.receiver import Receiver, running_receiver


@dataclass
class Hooks:
    factory: sessionmaker[Session]
    settings: Settings
    project_id: int

    def hook(self, url: str, events: tuple[str, ...] = ("export.ready",)) -> tuple[int, str]:
        """A registered hook's id and secret."""
        with self.factory() as session:
            body = WebhookCreate.model_validate({"url": url, "events": list(events)})
            hook = service.create_hook(session, self.project_id, body, None, 10)
            session.commit()
            return hook.id, hook.secret

    def delivery(self, hook_id: int, after_job_id: int | None = None) -> int:
        with self.factory() as session:
            hook = session.get(Webhook, hook_id)
            assert hook is not None
            body = service.event_body(
                WebhookEvent.export_ready, self.project_id, {"job_id": 7}, {"job": "x"}
            )
            kept = self.settings.webhook_deliveries_kept
            delivery = service.record_delivery(
                session, hook, WebhookEvent.export_ready, body, kept, after_job_id
            )
            session.commit()
            return delivery.id

    def deliver(self, delivery_id: int, **changes: object) -> float | None:
        return notify.deliver(self.factory, delivery_id, self.settings.model_copy(update=changes))

    def row(self, delivery_id: int) -> WebhookDelivery:
        with self.factory() as session:
            delivery = session.get(WebhookDelivery, delivery_id)
            assert delivery is not None
            return delivery

    def webhook(self, hook_id: int) -> Webhook:
        with self.factory() as session:
            hook = session.get(Webhook, hook_id)
            assert hook is not None
            return hook


@pytest.fixture
def hooks(api: Api, settings: Settings) -> Hooks:
    owner = api.user("owner@example.org")
    project = api.project(owner)
    quick = settings.model_copy(
        update={"webhook_timeout_s": 0.5, "webhook_retry_base_s": 10.0, "webhook_retry_max_s": 25.0}
    )
    return Hooks(api.app.state.sessionmaker, quick, project["id"])


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    with running_receiver(slow_s=1.5) as server:
        yield server


def test_a_delivery_is_signed_and_logged(hooks: Hooks, receiver: Receiver) -> None:
    hook_id, secret = hooks.hook(receiver.url("/ok"))
    delivery_id = hooks.delivery(hook_id)

    assert hooks.deliver(delivery_id) is None
    [got] = receiver.requests("/ok")
    assert got.signed_with(secret)
    assert not got.signed_with(secret + "x")
    assert got.headers["x-seagrass-event"] == "export.ready"
    assert got.headers["x-seagrass-delivery"] == str(delivery_id)
    assert got.headers["content-type"] == "application/json"
    payload = json.loads(got.body)
    assert payload["event"] == "export.ready"
    assert payload["project_id"] == hooks.project_id
    assert payload["data"] == {"job_id": 7} and payload["occurred_at"]
    row = hooks.row(delivery_id)
    assert (row.status, row.attempts, row.response_status, row.error) == ("succeeded", 1, 200, "")
    # The answer is read only as far as the log keeps it.
    assert row.response_excerpt.startswith("thanks") and len(row.response_excerpt) == 500
    assert row.duration_ms is not None and row.finished_at is not None
    # A finished delivery is never sent again (a re-delivered task message).
    assert hooks.deliver(delivery_id) is None
    assert len(receiver.requests()) == 1


def test_a_failing_receiver_is_retried_with_backoff_then_given_up(
    hooks: Hooks, receiver: Receiver
) -> None:
    hook_id, secret = hooks.hook(receiver.url("/fail"))
    delivery_id = hooks.delivery(hook_id)

    waits = [hooks.deliver(delivery_id, webhook_max_attempts=4) for _ in range(4)]
    # Doubling from the base, capped at the longest wait; the last attempt ends it.
    assert waits == [10.0, 20.0, 25.0, None]
    sent = receiver.requests("/fail")
    assert len(sent) == 4
    assert all(r.signed_with(secret) for r in sent)
    assert len({r.body for r in sent}) == 1, "every attempt sends the same signed body"
    row = hooks.row(delivery_id)
    assert (row.status, row.attempts, row.response_status) == ("failed", 4, 500)
    assert row.error == "answered HTTP 500" and row.response_excerpt == "receiver broke"
    hook = hooks.webhook(hook_id)
    assert hook.active and hook.consecutive_failures == 1


def test_a_retrying_delivery_shows_when_it_is_tried_next(hooks: Hooks, receiver: Receiver) -> None:
    hook_id, _ = hooks.hook(receiver.url("/flaky"))
    delivery_id = hooks.delivery(hook_id)
    assert hooks.deliver(delivery_id) == 10.0
    row = hooks.row(delivery_id)
    assert row.status == "retrying" and row.response_status == 503
    assert row.next_attempt_at is not None and row.last_attempt_at is not None
    assert (row.next_attempt_at - row.last_attempt_at).total_seconds() == pytest.approx(10, abs=1)
    assert hooks.deliver(delivery_id) is None
    row = hooks.row(delivery_id)
    assert (row.status, row.attempts, row.next_attempt_at) == ("succeeded", 2, None)


def test_a_hook_failing_again_and_again_is_paused(hooks: Hooks, receiver: Receiver) -> None:
    hook_id, _ = hooks.hook(receiver.url("/fail"))
    once = {"webhook_max_attempts": 1, "webhook_pause_after_failures": 2}
    first, second, queued = (hooks.delivery(hook_id) for _ in range(3))
    assert hooks.deliver(first, **once) is None
    assert hooks.webhook(hook_id).active
    assert hooks.deliver(second, **once) is None
    hook = hooks.webhook(hook_id)
    assert not hook.active and hook.paused_at is not None
    assert hook.paused_reason is not None
    assert "2 deliveries in a row failed (1 attempt each)" in hook.paused_reason
    assert "answered HTTP 500" in hook.paused_reason
    # What was queued before the pause is not sent, and says why.
    assert hooks.deliver(queued, **once) is None
    assert hooks.row(queued).status == "skipped"
    assert "paused" in hooks.row(queued).error
    assert len(receiver.requests()) == 2
    with hooks.factory() as session:
        assert service.subscribed_hooks(session, hooks.project_id, WebhookEvent.export_ready) == []
        service.resume_hook(session, service.get_hook(session, hooks.project_id, hook_id))
        session.commit()
    hook = hooks.webhook(hook_id)
    assert hook.active and hook.consecutive_failures == 0 and hook.paused_reason is None


def test_a_success_between_failures_starts_the_count_again(
    hooks: Hooks, receiver: Receiver
) -> None:
    failing, _ = hooks.hook(receiver.url("/fail"))
    once = {"webhook_max_attempts": 1, "webhook_pause_after_failures": 2}
    hooks.deliver(hooks.delivery(failing), **once)
    with hooks.factory() as session:
        hook = session.get(Webhook, failing)
        assert hook is not None
        hook.url = receiver.url("/ok")
        session.commit()
    hooks.deliver(hooks.delivery(failing), **once)
    assert hooks.webhook(failing).consecutive_failures == 0
    with hooks.factory() as session:
        hook = session.get(Webhook, failing)
        assert hook is not None
        hook.url = receiver.url("/fail")
        session.commit()
    hooks.deliver(hooks.delivery(failing), **once)
    hook = hooks.webhook(failing)
    assert hook.active and hook.consecutive_failures == 1


def test_a_slow_receiver_counts_as_a_failure_at_the_timeout(
    hooks: Hooks, receiver: Receiver
) -> None:
    hook_id, _ = hooks.hook(receiver.url("/slow"))
    delivery_id = hooks.delivery(hook_id)
    assert hooks.deliver(delivery_id, webhook_timeout_s=0.3) == 10.0
    row = hooks.row(delivery_id)
    assert row.status == "retrying" and row.response_status is None
    assert row.error == "no answer within 0.3 s"
    assert row.duration_ms is not None and row.duration_ms < 1500


def test_a_redirect_to_another_host_is_not_followed(hooks: Hooks) -> None:
    with running_receiver("localhost") as elsewhere:
        target = elsewhere.url("/ok")
        with running_receiver(redirect_to=target) as receiver:
            hook_id, _ = hooks.hook(receiver.url("/redirect"))
            delivery_id = hooks.delivery(hook_id)
            assert hooks.deliver(delivery_id) == 10.0
            assert len(receiver.requests("/redirect")) == 1
        assert elsewhere.requests() == []
    row = hooks.row(delivery_id)
    assert row.response_status == 302 and row.status == "retrying"
    assert f"a redirect to {target}" in row.error and "not followed" in row.error


def test_an_unreachable_receiver_says_it_could_not_connect(hooks: Hooks) -> None:
    with running_receiver() as gone:
        url = gone.url("/ok")
    hook_id, _ = hooks.hook(url)
    delivery_id = hooks.delivery(hook_id)
    assert hooks.deliver(delivery_id) == 10.0
    assert hooks.row(delivery_id).error.startswith("could not connect")


def test_the_log_keeps_the_newest_deliveries_of_each_hook(hooks: Hooks) -> None:
    hooks.settings = hooks.settings.model_copy(update={"webhook_deliveries_kept": 3})
    first, _ = hooks.hook("http://127.0.0.1:9/a")
    other, _ = hooks.hook("http://127.0.0.1:9/b")
    made = [hooks.delivery(first) for _ in range(5)]
    kept_other = hooks.delivery(other)
    with hooks.factory() as session:
        hook = service.get_hook(session, hooks.project_id, first)
        assert [d.id for d in service.list_deliveries(session, hook, 50)] == made[:1:-1]
        hook = service.get_hook(session, hooks.project_id, other)
        assert [d.id for d in service.list_deliveries(session, hook, 50)] == [kept_other]


def _job(hooks: Hooks, state: str) -> int:
    with hooks.factory() as session:
        job = Job(project_id=hooks.project_id, kind="export", state=state, inputs={})
        session.add(job)
        session.commit()
        return job.id


def test_an_event_raised_by_a_job_waits_until_the_job_succeeded(
    hooks: Hooks, receiver: Receiver
) -> None:
    hook_id, _ = hooks.hook(receiver.url("/ok"))
    job_id = _job(hooks, "running")
    delivery_id = hooks.delivery(hook_id, after_job_id=job_id)
    assert hooks.deliver(delivery_id, webhook_job_poll_s=0.5) == 0.5
    assert receiver.requests() == [] and hooks.row(delivery_id).attempts == 0
    with hooks.factory() as session:
        job = session.get(Job, job_id)
        assert job is not None
        job.state = "succeeded"
        session.commit()
    assert hooks.deliver(delivery_id) is None
    assert hooks.row(delivery_id).status == "succeeded" and len(receiver.requests()) == 1


def test_an_event_of_a_job_that_did_not_succeed_is_skipped(
    hooks: Hooks, receiver: Receiver
) -> None:
    hook_id, _ = hooks.hook(receiver.url("/ok"))
    cancelled = hooks.delivery(hook_id, after_job_id=_job(hooks, "cancelled"))
    assert hooks.deliver(cancelled) is None
    row = hooks.row(cancelled)
    assert row.status == "skipped" and "was cancelled" in row.error
    # A job that never finishes is not waited for past the longest task.
    stuck = hooks.delivery(hook_id, after_job_id=_job(hooks, "running"))
    assert hooks.deliver(stuck, task_soft_time_limit_s=0, task_time_limit_s=0) is None
    assert hooks.row(stuck).status == "skipped" and "was running" in hooks.row(stuck).error
    assert receiver.requests() == []
