"""Links the service hands out use the public URL (SEAGRASS_PUBLIC_URL), and where none
is set, so that links would open only on the server itself, the answer says so and
names the setting that fixes it."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.flows import notify
from app.main import create_app
from tests.app.conftest import Api

PUBLIC = "https://seagrass.example.org"


@pytest.mark.parametrize(
    ("public_url", "host", "local"),
    [
        ("", "127.0.0.1", True),
        ("", "0.0.0.0", True),
        ("", "localhost", True),
        ("http://localhost:8000", "0.0.0.0", True),
        ("http://[::1]:8000/", "0.0.0.0", True),
        ("http://127.0.1.1", "0.0.0.0", True),
        ("", "10.1.2.3", False),
        (PUBLIC, "127.0.0.1", False),
    ],
)
def test_links_that_open_only_on_the_server_are_named(
    settings: Settings, public_url: str, host: str, local: bool
) -> None:
    site = settings.model_copy(update={"public_url": public_url, "host": host})
    warning = site.local_links_warning()
    if not local:
        assert warning is None
        return
    assert warning is not None
    assert site.base_url() in warning and "SEAGRASS_PUBLIC_URL" in warning
    assert "only on the server itself" in warning


def _links(api: Api) -> tuple[dict[str, object], dict[str, object]]:
    admin = api.user("root@example.org", admin=True)
    pid = api.project(admin)["id"]
    invite = api.client.post(
        f"/api/v1/projects/{pid}/invites", json={"email": "diver@example.org"}, headers=admin
    )
    assert invite.status_code == 201
    members = invite.json()["members"]
    uid = next(m["user_id"] for m in members if m["email"] == "diver@example.org")
    made = api.client.post(f"/api/v1/users/{uid}/login-link", headers=admin)
    assert made.status_code == 201
    return invite.json()["login_link"], made.json()


def test_links_without_a_public_url_carry_the_warning(api: Api) -> None:
    invite, reset = _links(api)
    for link in (invite, reset):
        assert str(link["url"]).startswith("http://127.0.0.1:")
        assert "SEAGRASS_PUBLIC_URL" in str(link["warning"])


def test_every_link_handed_out_uses_the_public_url(settings: Settings) -> None:
    public = settings.model_copy(update={"public_url": PUBLIC + "/"})
    app = create_app(public)
    with TestClient(app) as client:
        invite, reset = _links(Api(app=app, client=client))
    app.state.engine.dispose()
    for link in (invite, reset):
        assert str(link["url"]).startswith(f"{PUBLIC}/api/v1/auth/login-link?token=")
        assert link["warning"] is None
    # Webhook messages (which carry the export and job addresses) build theirs alike.
    found = notify.links(7, public, job_id=3, version_id=2)
    assert found and all(url.startswith(f"{PUBLIC}/") for url in found.values())
    assert "//" not in found["job"].removeprefix("https://")
