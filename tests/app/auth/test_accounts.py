"""Accounts under hostile and careless use: one-time links that stay one-time under
concurrency, a login throttle that cannot lock the owner out, passwords set from an
invitation link and changed, deactivation, token expiry, proxies and headers."""

from __future__ import annotations

import asyncio
import datetime as dt
import threading
from collections.abc import Iterator

import httpx
import pytest
from fastapi.testclient import TestClient

from app.auth import service
from app.auth.models import ApiToken, User
from app.config import Settings
from tests.app.conftest import PASSWORD, Api, app_with, assert_problem
from tests.app.live import live_server

PARALLEL = 8


@pytest.fixture
def proxied(settings: Settings) -> Iterator[Api]:
    """The app behind a trusted proxy: X-Forwarded-For names the client."""
    yield from app_with(settings, trusted_proxies="*")


def _link_for(api: Api, email: str) -> str:
    with api.app.state.sessionmaker() as session:
        user = service.get_user_by_email(session, email)
        assert user is not None
        plain = service.create_login_link(session, user, 60)
        session.commit()
    return plain


def test_parallel_uses_of_one_link_spend_it_once(api: Api) -> None:
    api.user("ann@example.org")
    plain = _link_for(api, "ann@example.org")
    barrier = threading.Barrier(PARALLEL)
    outcomes: list[str] = []

    def spend() -> None:
        with api.app.state.sessionmaker() as session:
            barrier.wait()
            try:
                user = service.consume_login_link(session, plain).user
                service.create_browser_session(session, user, 1)
                session.commit()
                outcomes.append("won")
            except service.LinkRefused as exc:
                session.rollback()
                outcomes.append(exc.reason)

    threads = [threading.Thread(target=spend) for _ in range(PARALLEL)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(outcomes) == ["used"] * (PARALLEL - 1) + ["won"]


def test_parallel_link_requests_get_one_session(api: Api) -> None:
    api.user("ann@example.org")
    plain = _link_for(api, "ann@example.org")

    async def scenario(base: str) -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=base, timeout=30) as client:
            url = f"/api/v1/auth/login-link?token={plain}"
            return list(await asyncio.gather(*(client.get(url) for _ in range(PARALLEL))))

    with live_server(api.app) as base:
        responses = asyncio.run(scenario(base))
    codes = sorted(r.status_code for r in responses)
    assert codes == [303] + [410] * (PARALLEL - 1)
    assert sum("seagrass_session=" in r.headers.get("set-cookie", "") for r in responses) == 1


def test_hammering_address_does_not_lock_out_the_owner(proxied: Api) -> None:
    api = proxied
    api.user("ann@example.org")
    throttle = api.app.state.login_throttle
    now = [1000.0]
    throttle.pair.clock = throttle.account.clock = throttle.recent.clock = lambda: now[0]
    attacker = {"X-Forwarded-For": "203.0.113.9"}
    owner = {"X-Forwarded-For": "198.51.100.7"}
    wrong = {"email": "ann@example.org", "password": "guess"}
    right = {"email": "ann@example.org", "password": PASSWORD}
    refused = 0
    for _ in range(3 * int(throttle.pair.burst)):
        response = api.client.post("/api/v1/auth/login", json=wrong, headers=attacker)
        refused += response.status_code == 429
    assert refused == 2 * int(throttle.pair.burst)
    # The attacker's address is held back, even with the right password...
    assert_problem(api.client.post("/api/v1/auth/login", json=right, headers=attacker), 429)
    # ...while the owner elsewhere signs in.
    assert api.client.post("/api/v1/auth/login", json=right, headers=owner).status_code == 200
    # Guesses spread over many addresses spend the account's budget: then each address
    # gets one try per quiet window, and the owner from a clean one still gets in.
    for n in range(int(throttle.account.burst)):
        api.client.post(
            "/api/v1/auth/login",
            json=wrong,
            headers={"X-Forwarded-For": f"10.0.{n // 200}.{n % 200}"},
        )
    fresh = {"X-Forwarded-For": "10.9.9.9"}
    assert_problem(api.client.post("/api/v1/auth/login", json=wrong, headers=fresh), 401)
    again = api.client.post("/api/v1/auth/login", json=wrong, headers=fresh)
    assert "failed on it lately" in assert_problem(again, 429)["detail"]


def test_invited_person_sets_then_changes_password(api: Api) -> None:
    admin = api.user("root@example.org", admin=True)
    new = api.client.post("/api/v1/users", json={"email": "new@example.org"}, headers=admin)
    link = api.client.post(f"/api/v1/users/{new.json()['id']}/login-link", headers=admin).json()
    path = link["url"].split("://", 1)[1].split("/", 1)[1]
    assert api.client.get("/" + path, follow_redirects=False).status_code == 303
    csrf = {"X-CSRF-Token": api.client.cookies["seagrass_csrf"]}
    short = api.client.post("/api/v1/auth/password", json={"new_password": "short"}, headers=csrf)
    assert_problem(short, 422)
    first = {"new_password": "first password 1"}
    assert api.client.post("/api/v1/auth/password", json=first, headers=csrf).status_code == 204
    assert api.client.get("/api/v1/auth/me").json()["has_password"] is True
    # Changing it now needs the current one.
    change = {"new_password": "second password 2"}
    assert_problem(api.client.post("/api/v1/auth/password", json=change, headers=csrf), 422)
    wrong = {**change, "current_password": "nope"}
    assert_problem(api.client.post("/api/v1/auth/password", json=wrong, headers=csrf), 422)
    # Guessing the current password through a session meets the login limits.
    throttle = api.app.state.login_throttle
    for _ in range(int(throttle.pair.burst)):
        api.client.post("/api/v1/auth/password", json=wrong, headers=csrf)
    guessed = api.client.post("/api/v1/auth/password", json=wrong, headers=csrf)
    assert int(assert_problem(guessed, 429) and guessed.headers["retry-after"]) >= 1
    throttle.pair = type(throttle.pair)(per_minute=0, burst=1)  # lift it for the rest
    # A second browser signed in with the first password is signed out by the change.
    other = TestClient(api.app)
    login = {"email": "new@example.org", "password": "first password 1"}
    assert other.post("/api/v1/auth/login", json=login).status_code == 200
    good = {**change, "current_password": "first password 1"}
    assert api.client.post("/api/v1/auth/password", json=good, headers=csrf).status_code == 204
    assert api.client.get("/api/v1/auth/me").status_code == 200  # this browser stays in
    assert_problem(other.get("/api/v1/auth/me"), 401)
    assert_problem(other.post("/api/v1/auth/login", json=login), 401)
    login["password"] = "second password 2"
    assert other.post("/api/v1/auth/login", json=login).status_code == 200


def test_deactivated_user_is_stopped_at_once(api: Api) -> None:
    admin = api.user("root@example.org", admin=True)
    ann = api.user("ann@example.org")
    browser = TestClient(api.app)
    login = {"email": "ann@example.org", "password": PASSWORD}
    assert browser.post("/api/v1/auth/login", json=login).status_code == 200
    plain = _link_for(api, "ann@example.org")
    uid = api.users["ann@example.org"]
    assert_problem(
        api.client.patch(f"/api/v1/users/{uid}", json={"is_active": False}, headers=ann), 403
    )
    off = api.client.patch(f"/api/v1/users/{uid}", json={"is_active": False}, headers=admin)
    assert off.status_code == 200 and off.json()["is_active"] is False
    assert_problem(api.client.get("/api/v1/auth/me", headers=ann), 401)
    assert_problem(browser.get("/api/v1/auth/me"), 401)
    assert_problem(browser.post("/api/v1/auth/login", json=login), 401)
    spent = api.client.get(f"/api/v1/auth/login-link?token={plain}", follow_redirects=False)
    assert spent.status_code == 403 and "deactivated" in spent.text
    # No admin can lock themselves out this way.
    root = api.users["root@example.org"]
    self_off = api.client.patch(f"/api/v1/users/{root}", json={"is_active": False}, headers=admin)
    assert_problem(self_off, 409)
    on = api.client.patch(f"/api/v1/users/{uid}", json={"is_active": True}, headers=admin)
    assert on.status_code == 200
    assert api.client.get("/api/v1/auth/me", headers=ann).status_code == 200
    assert_problem(
        api.client.patch("/api/v1/users/999999", json={"is_active": False}, headers=admin), 404
    )
    assert_problem(
        api.client.patch(f"/api/v1/users/{2**63}", json={"is_active": False}, headers=admin), 422
    )


def test_api_tokens_may_expire(api: Api) -> None:
    ann = api.user("ann@example.org")
    made = api.client.post(
        "/api/v1/auth/tokens", json={"name": "auv", "expires_in_days": 7}, headers=ann
    )
    assert made.status_code == 201
    body = made.json()
    expires = dt.datetime.fromisoformat(body["expires_at"])
    assert dt.timedelta(days=6.9) < expires - dt.datetime.now(dt.UTC) < dt.timedelta(days=7.1)
    bearer = {"Authorization": f"Bearer {body['token']}"}
    assert api.client.get("/api/v1/auth/me", headers=bearer).status_code == 200
    with api.app.state.sessionmaker() as session:
        token = session.get(ApiToken, body["id"])
        assert token is not None
        token.expires_at = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
        session.commit()
    assert_problem(api.client.get("/api/v1/auth/me", headers=bearer), 401)
    for bad in (0, -1, 10**6, "soon"):
        response = api.client.post(
            "/api/v1/auth/tokens", json={"expires_in_days": bad}, headers=ann
        )
        assert_problem(response, 422)


def test_expired_link_shows_a_page_with_the_way_forward(api: Api) -> None:
    api.user("ann@example.org")
    plain = _link_for(api, "ann@example.org")
    with api.app.state.sessionmaker() as session:
        from app.auth.models import LoginLink

        link = session.query(LoginLink).one()
        link.expires_at = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=1)
        session.commit()
    page = api.client.get(f"/api/v1/auth/login-link?token={plain}", follow_redirects=False)
    assert page.status_code == 410 and "expired" in page.text and "/#/login" in page.text
    unknown = api.client.get("/api/v1/auth/login-link?token=nope", follow_redirects=False)
    assert unknown.status_code == 404 and unknown.headers["content-type"].startswith("text/html")


def _cookie_flags(response: httpx.Response) -> list[bool]:
    return ["secure" in c.lower() for c in response.headers.get_list("set-cookie")]


def test_secure_cookies_behind_https(settings: Settings) -> None:
    https = {"X-Forwarded-Proto": "https", "X-Forwarded-For": "198.51.100.7"}
    for n, (update, headers, secure) in enumerate(
        [
            ({}, https, False),  # no trusted proxy: the header is ignored
            ({"trusted_proxies": "*"}, https, True),
            ({"trusted_proxies": "*"}, {}, False),
            ({"public_url": "https://seagrass.example.org"}, {}, True),
        ]
    ):
        login = {"email": f"ann{n}@example.org", "password": PASSWORD}
        for api in app_with(settings, **update):
            api.user(login["email"])
            response = api.client.post("/api/v1/auth/login", json=login, headers=headers)
            assert response.status_code == 200
            assert _cookie_flags(response) == [secure, secure], update


def test_ui_and_api_send_security_headers(settings: Settings) -> None:
    from app.main import DEFAULT_FRONTEND_DIR

    for api in app_with(settings, frontend_dir=DEFAULT_FRONTEND_DIR):
        for path in ("/", "/api/v1/auth/me", "/healthz"):
            headers = api.client.get(path).headers
            csp = headers["content-security-policy"]
            assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
            assert headers["x-frame-options"] == "DENY"
            assert headers["referrer-policy"] == "no-referrer"


def test_login_links_use_the_public_url(settings: Settings) -> None:
    for n, (update, prefix) in enumerate(
        [
            ({"public_url": "https://seagrass.example.org/"}, "https://seagrass.example.org/api/"),
            ({"port": 8765}, "http://127.0.0.1:8765/api/"),
        ]
    ):
        for api in app_with(settings, **update):
            admin = api.user(f"root{n}@example.org", admin=True)
            uid = api.users[f"root{n}@example.org"]
            link = api.client.post(f"/api/v1/users/{uid}/login-link", headers=admin)
            assert link.json()["url"].startswith(prefix)


def test_user_rows_keep_their_state(api: Api) -> None:
    # Deactivation is reversible and loses nothing stored.
    admin = api.user("root@example.org", admin=True)
    api.user("ann@example.org")
    uid = api.users["ann@example.org"]
    api.client.patch(f"/api/v1/users/{uid}", json={"is_active": False}, headers=admin)
    with api.app.state.sessionmaker() as session:
        user = session.get(User, uid)
        assert user is not None and user.password_hash and not user.is_active
