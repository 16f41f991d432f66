"""A signed-in (or merely hostile) person against the account machinery: a login
throttle that slows guessing addresses but never the owner, login links that a newer
link or a new password spends, a cap on API tokens, and a login link that asks before
it replaces someone's session."""

from __future__ import annotations

import re
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from app.auth import service
from app.auth.models import LoginLink
from app.config import Settings
from tests.app.conftest import PASSWORD, Api, app_with, assert_problem


@pytest.fixture
def proxied(settings: Settings) -> Iterator[Api]:
    """Behind a trusted proxy, so X-Forwarded-For names the client's address."""
    yield from app_with(settings, trusted_proxies="*")


def _freeze(throttle: service.LoginThrottle) -> list[float]:
    """Every limiter of the throttle on one clock the test moves."""
    now = [1000.0]
    for limiter in vars(throttle).values():
        limiter.clock = lambda: now[0]
    return now


def _login(api: Api, password: str, address: str) -> int:
    response = api.client.post(
        "/api/v1/auth/login",
        json={"email": "owner@example.org", "password": password},
        headers={"X-Forwarded-For": address},
    )
    return response.status_code


def test_guessing_from_many_addresses_does_not_lock_the_owner_out(proxied: Api) -> None:
    api = proxied
    api.user("owner@example.org")
    throttle = api.app.state.login_throttle
    now = _freeze(throttle)
    for n in range(5):
        codes = [_login(api, "guess", f"203.0.113.{n}") for _ in range(10)]
        assert codes == [401] * 10
    # The account's budget is spent, yet the owner from a sixth address gets in...
    assert _login(api, PASSWORD, "198.51.100.6") == 200
    # ...and keeps getting in while the attacker goes on at five failures a minute.
    for minute in range(1, 4):
        now[0] += 60
        attacker = [_login(api, "guess", f"203.0.113.{n}") for n in range(5)]
        assert attacker == [401] * 5  # the account's steady five a minute...
        assert _login(api, "guess", "203.0.113.0") == 429  # ...and not one more
        assert _login(api, PASSWORD, f"198.51.100.{10 + minute}") == 200
    # An address that failed lately is refused, saying what still works.
    refused = api.client.post(
        "/api/v1/auth/login",
        json={"email": "owner@example.org", "password": PASSWORD},
        headers={"X-Forwarded-For": "203.0.113.0"},
    )
    body = assert_problem(refused, 429)
    assert "address without recent failures" in body["detail"]
    assert int(refused.headers["retry-after"]) >= 1


def test_a_guessing_address_gets_one_try_per_quiet_window(proxied: Api) -> None:
    api = proxied
    api.user("owner@example.org")
    throttle = api.app.state.login_throttle
    now = _freeze(throttle)
    for n in range(int(throttle.account.burst)):
        assert _login(api, "guess", f"10.0.0.{n}") == 401
    assert _login(api, "guess", "10.1.1.1") == 401
    assert _login(api, "guess", "10.1.1.1") == 429
    now[0] += 60 * api.app.state.settings.login_quiet_minutes
    assert _login(api, "guess", "10.1.1.1") == 401


def _link(api: Api, email: str) -> str:
    with api.app.state.sessionmaker() as session:
        user = service.get_user_by_email(session, email)
        assert user is not None
        plain = service.create_login_link(session, user, 60)
        session.commit()
    return f"/api/v1/auth/login-link?token={plain}"


def _open(api: Api, link: str) -> int:
    api.client.cookies.clear()
    return api.client.get(link, follow_redirects=False).status_code


def test_a_newer_link_spends_the_older_ones(api: Api) -> None:
    api.user("ann@example.org")
    first = _link(api, "ann@example.org")
    second = _link(api, "ann@example.org")
    assert _open(api, first) == 410
    assert _open(api, second) == 303
    assert _open(api, second) == 410


def test_using_a_link_spends_every_other_one(api: Api) -> None:
    api.user("ann@example.org")
    older = _link(api, "ann@example.org")
    newer = _link(api, "ann@example.org")
    # Even had both stayed unused (two issued at the same instant), one use ends both.
    with api.app.state.sessionmaker() as session:
        for row in session.query(LoginLink):
            row.used_at = None
        session.commit()
    assert _open(api, newer) == 303
    assert _open(api, older) == 410


def test_a_password_change_spends_links_issued_before_it(api: Api) -> None:
    ann = api.user("ann@example.org")
    link = _link(api, "ann@example.org")
    change = {"current_password": PASSWORD, "new_password": "a brand new one"}
    assert api.client.post("/api/v1/auth/password", json=change, headers=ann).status_code == 204
    response = api.client.get(link, follow_redirects=False)
    assert response.status_code == 410 and "replaced" in response.text


def test_api_tokens_per_user_are_capped(settings: Settings) -> None:
    for api in app_with(settings, api_tokens_per_user=3):
        ann = api.user("ann@example.org")  # holds one token already
        made = [
            api.client.post("/api/v1/auth/tokens", json={"name": f"t{i}"}, headers=ann)
            for i in range(2)
        ]
        assert [m.status_code for m in made] == [201, 201]
        over = api.client.post("/api/v1/auth/tokens", json={"name": "x"}, headers=ann)
        detail = assert_problem(over, 409)["detail"]
        assert "3 live API tokens" in detail and "revoke" in detail.lower()
        assert len(api.client.get("/api/v1/auth/tokens", headers=ann).json()) == 3
        # Revoking one (or one expiring) makes room.
        revoked = api.client.delete(f"/api/v1/auth/tokens/{made[0].json()['id']}", headers=ann)
        assert revoked.status_code == 204
        again = api.client.post("/api/v1/auth/tokens", json={"name": "y"}, headers=ann)
        assert again.status_code == 201
        # Each user has a cap of their own.
        bo = api.user("bo@example.org")
        assert api.client.post("/api/v1/auth/tokens", json={}, headers=bo).status_code == 201


def _signed_in_browser(api: Api, email: str) -> TestClient:
    browser = TestClient(api.app)
    login = browser.post("/api/v1/auth/login", json={"email": email, "password": PASSWORD})
    assert login.status_code == 200
    return browser


def _me(browser: TestClient) -> str:
    return str(browser.get("/api/v1/auth/me").json()["email"])


def test_a_link_asks_before_switching_a_signed_in_browser(api: Api) -> None:
    api.user("victim@example.org")
    api.user("attacker@example.org")
    browser = _signed_in_browser(api, "victim@example.org")
    link = _link(api, "attacker@example.org")
    page = browser.get(link, follow_redirects=False)
    assert page.status_code == 200 and "Switch account?" in page.text
    assert "victim@example.org" in page.text and "attacker@example.org" in page.text
    assert page.headers["cache-control"] == "no-store"
    assert _me(browser) == "victim@example.org"
    token = re.search(r'name="token" value="([^"]+)"', page.text)
    csrf = re.search(r'name="csrf_token" value="([^"]+)"', page.text)
    assert token and csrf
    # Another site's form: no CSRF token (and a lax cookie stays behind); nothing changes.
    forged = browser.post("/api/v1/auth/login-link", data={"token": token[1]})
    assert forged.status_code == 403 and "Nothing changed" in forged.text
    cookieless = TestClient(api.app).post(
        "/api/v1/auth/login-link", data={"token": token[1], "csrf_token": csrf[1]}
    )
    assert cookieless.status_code == 403
    assert _me(browser) == "victim@example.org"
    # The page's own button switches, and ends the old session.
    old_session = browser.cookies["seagrass_session"]
    switched = browser.post(
        "/api/v1/auth/login-link",
        data={"token": token[1], "csrf_token": csrf[1]},
        follow_redirects=False,
    )
    assert switched.status_code == 303
    assert _me(browser) == "attacker@example.org"
    with api.app.state.sessionmaker() as session:
        assert service.user_for_browser_session(session, old_session) is None
    # The link is spent now.
    assert browser.get(link, follow_redirects=False).status_code == 410


def test_a_link_signs_in_directly_without_a_session_or_for_the_same_person(api: Api) -> None:
    api.user("ann@example.org")
    assert _open(api, _link(api, "ann@example.org")) == 303
    browser = _signed_in_browser(api, "ann@example.org")
    assert browser.get(_link(api, "ann@example.org"), follow_redirects=False).status_code == 303
    # A spent link in a signed-in browser shows the spent-link page, not a question.
    spent = _link(api, "ann@example.org")
    _link(api, "ann@example.org")
    assert browser.get(spent, follow_redirects=False).status_code == 410
    oversized = browser.post("/api/v1/auth/login-link", data={"token": "x" * 500})
    assert_problem(oversized, 422)
    assert_problem(browser.post("/api/v1/auth/login-link", json={"token": spent}), 422)


def test_a_confirmed_switch_to_a_bad_link_keeps_the_session(api: Api) -> None:
    api.user("ann@example.org")
    api.user("bo@example.org")
    browser = _signed_in_browser(api, "ann@example.org")
    page = browser.get(_link(api, "bo@example.org"), follow_redirects=False)
    csrf = re.search(r'name="csrf_token" value="([^"]+)"', page.text)
    assert csrf
    form = {"token": "no-such-link", "csrf_token": csrf[1]}
    unknown = browser.post("/api/v1/auth/login-link", data=form, follow_redirects=False)
    assert unknown.status_code == 404 and "not valid" in unknown.text
    assert _me(browser) == "ann@example.org"
