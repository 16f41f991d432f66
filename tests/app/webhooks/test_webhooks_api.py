"""The webhook endpoints: project admins only, secrets shown once, the URL kept as typed,
every bad URL refused with nothing stored, other projects' hooks answering 404."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from app.config import Settings
from app.queue import get_queue_client
from app.webhooks import service
from app.webhooks.models import Webhook, WebhookDelivery, WebhookEvent
from tests.app.conftest import Api, assert_problem

EVENTS = ["export.ready", "training.finished"]


@pytest.fixture
def owner(api: Api) -> dict[str, str]:
    return api.user("owner@example.org")


@pytest.fixture
def project_id(api: Api, owner: dict[str, str]) -> int:
    return int(api.project(owner)["id"])


def _base(project_id: int) -> str:
    return f"/api/v1/projects/{project_id}/webhooks"


def _create(api: Api, headers: dict[str, str], project_id: int, **body: Any) -> Any:
    return api.client.post(
        _base(project_id),
        json={"url": "https://example.org/hooks", "events": EVENTS, **body},
        headers=headers,
    )


def _stored(api: Api) -> list[Webhook]:
    with api.app.state.sessionmaker() as session:
        return list(session.query(Webhook).order_by(Webhook.id))


def test_the_secret_is_shown_once_and_the_url_as_typed(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    url = "https://Hooks.Example.org:8443/seagrass/in?token=a%20b&x=1"
    response = _create(api, owner, project_id, url=url, events=[*EVENTS, "export.ready"])
    assert response.status_code == 201, response.text
    made = response.json()
    assert made["url"] == url
    assert made["events"] == EVENTS
    assert made["state"] == "active" and made["paused_reason"] is None
    assert made["secret"].startswith("whsec_") and len(made["secret"]) > 40
    assert made["signature_header"] == "X-Seagrass-Signature"
    [stored] = _stored(api)
    assert stored.secret == made["secret"], "the worker signs with the stored secret"

    listed = api.client.get(_base(project_id), headers=owner).json()
    read = api.client.get(f"{_base(project_id)}/{made['id']}", headers=owner).json()
    for shown in (listed[0], read):
        assert "secret" not in shown and made["secret"] not in str(shown)
        assert shown["url"] == url

    rotated = api.client.post(f"{_base(project_id)}/{made['id']}/rotate-secret", headers=owner)
    assert rotated.status_code == 200, rotated.text
    assert rotated.json()["secret"] not in (made["secret"], "")
    assert _stored(api)[0].secret == rotated.json()["secret"]


BAD_URLS = [
    ("ftp://example.org/hook", "only http:// and https://"),
    ("javascript:alert(1)", "only http:// and https://"),
    ("file:///etc/passwd", "only http:// and https://"),
    ("example.org/hook", "only http:// and https://"),
    ("/relative/path", "only http:// and https://"),
    ("https://", "needs a host name"),
    ("http:///no-host", "needs a host name"),
    ("https://exa mple.org/", "space"),
    ("https://example.org/a\nb", "line break"),
    ("https://bücher.example/hook", "non-ASCII"),
    ("https://example.org:99999/", "not a valid URL"),
    ("https://example.org:0/", "port"),
    ("https://[::1/", "not a valid URL"),
    ("", "give the URL"),
    ("https://example.org/" + "a" * 2000, "at most 2000 characters"),
]


@pytest.mark.parametrize(("url", "says"), BAD_URLS)
def test_a_bad_url_is_refused_and_nothing_stored(
    api: Api, owner: dict[str, str], project_id: int, url: str, says: str
) -> None:
    body = assert_problem(_create(api, owner, project_id, url=url), 422)
    assert says in str(body["errors"])
    assert _stored(api) == []


@pytest.mark.parametrize(
    "body",
    [
        {"url": 123},
        {"url": None},
        {"url": ["https://example.org"]},
        {"events": []},
        {"events": "export.ready"},
        {"events": ["export.done"]},
        {"events": ["ping"]},
        {"events": ["export.ready"] * 21},
        {"secret": "mine"},
    ],
)
def test_bad_fields_are_refused(
    api: Api, owner: dict[str, str], project_id: int, body: dict[str, Any]
) -> None:
    assert_problem(_create(api, owner, project_id, **body), 422)
    assert _stored(api) == []


def test_the_number_of_hooks_per_project_is_bounded(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    limit = Settings().webhook_max_per_project
    for n in range(limit):
        assert _create(api, owner, project_id, url=f"https://example.org/{n}").status_code == 201
    body = assert_problem(_create(api, owner, project_id), 409)
    assert "delete one" in body["detail"]
    assert len(_stored(api)) == limit


def test_only_project_admins_see_or_change_hooks(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    hook_id = _create(api, owner, project_id).json()["id"]
    for role in ("annotator", "viewer"):
        headers = api.user(f"{role}@example.org")
        api.add_member(owner, project_id, f"{role}@example.org", role)
        assert_problem(api.client.get(_base(project_id), headers=headers), 403)
        assert_problem(_create(api, headers, project_id), 403)
        assert_problem(api.client.delete(f"{_base(project_id)}/{hook_id}", headers=headers), 403)
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.get(_base(project_id), headers=stranger), 404)
    assert_problem(api.client.get(_base(project_id)), 401)
    assert len(_stored(api)) == 1


@pytest.mark.parametrize(
    ("method", "suffix"),
    [
        ("get", ""),
        ("delete", ""),
        ("get", "/deliveries"),
        ("post", "/resume"),
        ("post", "/rotate-secret"),
        ("post", "/test"),
    ],
)
def test_another_projects_hook_answers_404(
    api: Api, owner: dict[str, str], project_id: int, method: str, suffix: str
) -> None:
    other = api.user("other@example.org")
    other_project = int(api.project(other)["id"])
    theirs = _create(api, other, other_project).json()
    mine = f"{_base(project_id)}/{theirs['id']}{suffix}"
    body = assert_problem(api.client.request(method, mine, headers=owner), 404)
    assert "not found" in body["detail"]
    unknown = f"{_base(project_id)}/999999{suffix}"
    assert_problem(api.client.request(method, unknown, headers=owner), 404)
    huge = f"{_base(project_id)}/{2**40}{suffix}"
    assert_problem(api.client.request(method, huge, headers=owner), 422)
    [kept] = [h for h in _stored(api) if h.id == theirs["id"]]
    assert kept.secret == theirs["secret"] and kept.active


def _deliveries(api: Api, hook_id: int, count: int) -> list[int]:
    with api.app.state.sessionmaker() as session:
        hook = session.get(Webhook, hook_id)
        assert hook is not None
        made = [
            service.record_delivery(session, hook, WebhookEvent.export_ready, "{}", 50).id
            for _ in range(count)
        ]
        session.commit()
        return made


def test_the_delivery_log_newest_first_and_delete_takes_it_along(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    hook_id = _create(api, owner, project_id).json()["id"]
    made = _deliveries(api, hook_id, 3)
    url = f"{_base(project_id)}/{hook_id}/deliveries"
    log = api.client.get(url, headers=owner).json()
    assert [d["id"] for d in log] == made[::-1]
    assert log[0]["status"] == "queued" and log[0]["event"] == "export.ready"
    assert [d["id"] for d in api.client.get(url, params={"limit": 1}, headers=owner).json()] == [
        made[-1]
    ]
    for limit in ("0", "5000", "many"):
        assert_problem(api.client.get(url, params={"limit": limit}, headers=owner), 422)
    response = api.client.delete(f"{_base(project_id)}/{hook_id}", headers=owner)
    assert response.status_code == 204
    assert_problem(api.client.get(f"{_base(project_id)}/{hook_id}", headers=owner), 404)
    with api.app.state.sessionmaker() as session:
        assert session.query(WebhookDelivery).count() == 0


def test_a_paused_hook_says_why_and_can_be_resumed(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    hook_id = _create(api, owner, project_id).json()["id"]
    with api.app.state.sessionmaker() as session:
        hook = session.get(Webhook, hook_id)
        assert hook is not None
        hook.active, hook.consecutive_failures = False, 5
        hook.paused_reason = "5 deliveries in a row failed (5 attempts each)"
        session.commit()
    shown = api.client.get(f"{_base(project_id)}/{hook_id}", headers=owner).json()
    assert shown["state"] == "paused" and "5 deliveries" in shown["paused_reason"]
    assert_problem(api.client.post(f"{_base(project_id)}/{hook_id}/test", headers=owner), 409)
    resumed = api.client.post(f"{_base(project_id)}/{hook_id}/resume", headers=owner)
    assert resumed.status_code == 200, resumed.text
    body = resumed.json()
    assert (body["state"], body["paused_reason"], body["consecutive_failures"]) == (
        "active",
        None,
        0,
    )


def test_a_test_delivery_is_queued_for_the_worker(
    api: Api, owner: dict[str, str], project_id: int, tmp_path: Path
) -> None:
    broker_dir = tmp_path / "broker"
    api.app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=broker_dir))
    hook_id = _create(api, owner, project_id).json()["id"]
    response = api.client.post(f"{_base(project_id)}/{hook_id}/test", headers=owner)
    assert response.status_code == 202, response.text
    delivery = response.json()
    assert (delivery["event"], delivery["status"], delivery["attempts"]) == ("ping", "queued", 0)
    [message] = (broker_dir / "messages").glob("*.msg")
    assert "seagrass.deliver_webhook" in message.read_text()


def test_a_test_delivery_without_a_broker_says_so(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    api.app.state.queue = get_queue_client(
        Settings(broker_url="redis://127.0.0.1:1/0", broker_connect_timeout_s=0.2)
    )
    hook_id = _create(api, owner, project_id).json()["id"]
    sent = api.client.post(f"{_base(project_id)}/{hook_id}/test", headers=owner)
    body = assert_problem(sent, 503)
    assert "not queued" in body["detail"] and "broker" in body["detail"]
    assert int(sent.headers["Retry-After"]) > 0
    [logged] = api.client.get(f"{_base(project_id)}/{hook_id}/deliveries", headers=owner).json()
    assert logged["status"] == "skipped" and "not queued" in logged["error"]


def test_deleting_the_project_removes_its_hooks_and_their_log(
    api: Api, owner: dict[str, str], project_id: int
) -> None:
    hook_id = _create(api, owner, project_id).json()["id"]
    _deliveries(api, hook_id, 2)
    response = api.client.delete(f"/api/v1/projects/{project_id}", headers=owner)
    assert response.status_code == 204, response.text
    assert _stored(api) == []
    with api.app.state.sessionmaker() as session:
        assert session.query(WebhookDelivery).count() == 0
