"""Signed-in people cannot mint accounts: who may create a project, who may invite a
person who has no account, and add/invite answers that do not tell whether an e-mail
has an account."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.auth.service import get_user_by_email
from app.config import Settings
from app.main import create_app
from tests.app.conftest import Api, assert_problem


def _path(url: str) -> str:
    return "/" + url.split("://", 1)[1].split("/", 1)[1]


@pytest.fixture
def open_invites(settings: Settings) -> Iterator[Api]:
    """A site that lets project admins invite new people."""
    app = create_app(settings.model_copy(update={"project_admins_may_invite": True}))
    with TestClient(app) as client:
        yield Api(app=app, client=client)
    app.state.engine.dispose()


def test_a_viewer_cannot_create_a_project_to_invite_from(api: Api) -> None:
    owner = api.user("owner@example.org")
    viewer = api.user("viewer@example.org", may_create_projects=False)
    pid = api.project(owner)["id"]
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    refused = api.client.post("/api/v1/projects", json={"name": "Mine"}, headers=viewer)
    detail = assert_problem(refused, 403)["detail"]
    assert "site administrator" in detail and "allow" in detail
    assert [p["id"] for p in api.client.get("/api/v1/projects", headers=viewer).json()] == [pid]
    me = api.client.get("/api/v1/auth/me", headers=viewer).json()
    assert me["can_create_projects"] is False and me["can_invite_new_people"] is False


def test_site_admin_allows_a_user_to_create_projects(api: Api) -> None:
    admin = api.user("root@example.org", admin=True, may_create_projects=False)
    ann = api.user("ann@example.org", may_create_projects=False)
    assert api.client.post("/api/v1/projects", json={"name": "A"}, headers=admin).status_code == 201
    uid = api.users["ann@example.org"]
    # Only a site admin may allow it, ann least of all herself.
    self_allow = api.client.patch(
        f"/api/v1/users/{uid}", json={"may_create_projects": True}, headers=ann
    )
    assert_problem(self_allow, 403)
    assert_problem(api.client.patch(f"/api/v1/users/{uid}", json={"x": 1}, headers=admin), 422)
    maybe = {"may_create_projects": "maybe"}
    assert_problem(api.client.patch(f"/api/v1/users/{uid}", json=maybe, headers=admin), 422)
    allow = {"may_create_projects": True}
    assert_problem(api.client.patch("/api/v1/users/999", json=allow, headers=admin), 404)
    allowed = api.client.patch(f"/api/v1/users/{uid}", json=allow, headers=admin)
    assert allowed.status_code == 200 and allowed.json()["may_create_projects"] is True
    assert api.client.get("/api/v1/auth/me", headers=ann).json()["can_create_projects"] is True
    assert api.client.post("/api/v1/projects", json={"name": "B"}, headers=ann).status_code == 201
    api.client.patch(f"/api/v1/users/{uid}", json={"may_create_projects": False}, headers=admin)
    assert_problem(api.client.post("/api/v1/projects", json={"name": "C"}, headers=ann), 403)
    # A new user can be made allowed at once.
    made = api.client.post(
        "/api/v1/users",
        json={"email": "bo@example.org", "may_create_projects": True},
        headers=admin,
    )
    assert made.status_code == 201 and made.json()["may_create_projects"] is True


def test_everyone_may_create_projects_where_the_site_says_so(settings: Settings) -> None:
    app = create_app(settings.model_copy(update={"project_creators": "everyone"}))
    with TestClient(app) as client:
        api = Api(app=app, client=client)
        ann = api.user("ann@example.org", may_create_projects=False)
        assert (
            api.client.post("/api/v1/projects", json={"name": "A"}, headers=ann).status_code == 201
        )
    app.state.engine.dispose()


def test_project_admins_may_not_invite_unless_the_site_allows(api: Api) -> None:
    owner = api.user("owner@example.org")
    api.user("exists@example.org")
    pid = api.project(owner)["id"]
    invites = f"/api/v1/projects/{pid}/invites"
    # Refused alike for an e-mail with an account and one without.
    for email in ("new@example.org", "exists@example.org"):
        refused = api.client.post(invites, json={"email": email}, headers=owner)
        assert "site administrator" in assert_problem(refused, 403)["detail"]
    members = api.client.get(f"/api/v1/projects/{pid}/members", headers=owner).json()
    assert [m["email"] for m in members] == ["owner@example.org"]


def _answers(api: Api, headers: dict[str, str], path: str, email: str) -> tuple[int, Any]:
    response = api.client.post(path, json={"email": email, "role": "annotator"}, headers=headers)
    body = response.json()
    shape = sorted(body) if isinstance(body, dict) else sorted(body[-1])
    return response.status_code, shape


def test_add_and_invite_answer_alike_with_or_without_an_account(open_invites: Api) -> None:
    api = open_invites
    owner = api.user("owner@example.org")
    api.user("exists@example.org")
    api.user("exists2@example.org")
    pid = api.project(owner)["id"]
    members = f"/api/v1/projects/{pid}/members"
    invites = f"/api/v1/projects/{pid}/invites"
    assert _answers(api, owner, members, "exists@example.org") == _answers(
        api, owner, members, "nobody@example.org"
    )
    assert _answers(api, owner, invites, "exists2@example.org") == _answers(
        api, owner, invites, "New@Example.org"
    )
    listed = api.client.get(members, headers=owner).json()
    assert {m["email"]: m["role"] for m in listed} == {
        "owner@example.org": "admin",
        "exists@example.org": "annotator",
        "nobody@example.org": "annotator",
        "exists2@example.org": "annotator",
        "new@example.org": "annotator",
    }
    assert_problem(api.client.post(invites, json={"email": "not-an-email"}, headers=owner), 422)
    assert_problem(api.client.post(members, json={"email": "no-at-sign"}, headers=owner), 422)
    assert_problem(api.client.post(invites, json={"email": "new@example.org"}, headers=owner), 409)


def test_invite_links_sign_in_only_the_account_they_made(open_invites: Api) -> None:
    api = open_invites
    owner = api.user("owner@example.org")
    api.user("exists@example.org")
    pid = api.project(owner)["id"]
    invites = f"/api/v1/projects/{pid}/invites"
    made = api.client.post(
        invites, json={"email": "new@example.org", "role": "annotator"}, headers=owner
    )
    landed = api.client.get(_path(made.json()["login_link"]["url"]), follow_redirects=False)
    # They set their password, then land in the project they were invited to.
    assert landed.status_code == 303
    assert landed.headers["location"] == f"/#/account?set-password&project={pid}"
    me = api.client.get("/api/v1/auth/me").json()
    assert me["email"] == "new@example.org" and me["has_password"] is False
    assert me["memberships"] == [{"project_id": pid, "role": "annotator"}]
    api.client.cookies.clear()
    # The link for an existing account signs nobody in: it says to sign in as usual.
    other = api.client.post(invites, json={"email": "exists@example.org"}, headers=owner)
    page = api.client.get(_path(other.json()["login_link"]["url"]), follow_redirects=False)
    assert page.status_code == 200 and "already have an account" in page.text
    assert "seagrass_session" not in page.headers.get("set-cookie", "")
    assert_problem(api.client.get("/api/v1/auth/me"), 401)


def test_members_made_without_an_account_cannot_sign_in_until_a_site_admin_says(api: Api) -> None:
    admin = api.user("root@example.org", admin=True)
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    api.add_member(owner, pid, "diver@example.org", "viewer")
    users = api.client.get("/api/v1/users", headers=admin).json()
    diver = next(u for u in users if u["email"] == "diver@example.org")
    assert diver["has_password"] is False and diver["may_create_projects"] is False
    # No password and no link: nobody holds a way in, so nothing was minted.
    login = {"email": "diver@example.org", "password": ""}
    assert_problem(api.client.post("/api/v1/auth/login", json=login), 401)
    link = api.client.post(f"/api/v1/users/{diver['id']}/login-link", headers=admin).json()
    assert api.client.get(_path(link["url"]), follow_redirects=False).status_code == 303
    me = api.client.get("/api/v1/auth/me").json()
    assert me["memberships"] == [{"project_id": pid, "role": "viewer"}]


def test_a_project_holds_a_bounded_number_of_members(settings: Settings) -> None:
    app = create_app(settings.model_copy(update={"project_members_max": 3}))
    with TestClient(app) as client:
        api = Api(app=app, client=client)
        owner = api.user("owner@example.org")
        pid = api.project(owner)["id"]
        api.add_member(owner, pid, "a@example.org", "viewer")
        api.add_member(owner, pid, "b@example.org", "viewer")
        full = client.post(
            f"/api/v1/projects/{pid}/members", json={"email": "c@example.org"}, headers=owner
        )
        assert "3 members" in assert_problem(full, 409)["detail"]
        with app.state.sessionmaker() as session:
            assert get_user_by_email(session, "c@example.org") is None  # nothing stored half
    app.state.engine.dispose()


def test_inviting_or_adding_a_member_again_says_they_already_are(open_invites: Api) -> None:
    api = open_invites
    owner = api.user("owner@example.org")
    pid = api.project(owner)["id"]
    members = f"/api/v1/projects/{pid}/members"
    invites = f"/api/v1/projects/{pid}/invites"
    first = api.client.post(
        invites, json={"email": "diver@example.org", "role": "annotator"}, headers=owner
    )
    assert first.status_code == 201
    for path in (invites, members):
        for role in ("annotator", "admin"):
            again = api.client.post(
                path, json={"email": "Diver@example.org", "role": role}, headers=owner
            )
            detail = assert_problem(again, 409)["detail"]
            assert "diver@example.org is already a member of this project, as annotator" in detail
            assert "change their role" in detail and "nothing was sent" in detail
    listed = api.client.get(members, headers=owner).json()
    assert {m["email"]: m["role"] for m in listed}["diver@example.org"] == "annotator"
    # Another project's admin learns nothing from it: there the address is simply added.
    other = api.user("other@example.org")
    elsewhere = api.project(other)["id"]
    added = api.client.post(
        f"/api/v1/projects/{elsewhere}/invites", json={"email": "diver@example.org"}, headers=other
    )
    assert added.status_code == 201
