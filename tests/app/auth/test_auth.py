"""Auth through HTTP: passwords, cookies with CSRF, API tokens, login links, admins."""

from __future__ import annotations

from app.auth import service
from tests.app.conftest import PASSWORD, Api, assert_problem


def _login(api: Api, email: str, password: str = PASSWORD) -> str:
    response = api.client.post("/api/v1/auth/login", json={"email": email, "password": password})
    assert response.status_code == 200, response.text
    return str(response.json()["csrf_token"])


def test_login_sets_httponly_session_and_readable_csrf_cookie(api: Api) -> None:
    api.user("ann@example.org")
    response = api.client.post(
        "/api/v1/auth/login", json={"email": "ANN@example.org ", "password": PASSWORD}
    )
    assert response.status_code == 200
    cookies = response.headers.get_list("set-cookie")
    session_cookie = next(c for c in cookies if c.startswith("seagrass_session="))
    csrf_cookie = next(c for c in cookies if c.startswith("seagrass_csrf="))
    assert "HttpOnly" in session_cookie and "SameSite=lax" in session_cookie
    assert "HttpOnly" not in csrf_cookie
    assert response.json()["csrf_token"] in csrf_cookie
    me = api.client.get("/api/v1/auth/me")
    assert me.status_code == 200 and me.json()["email"] == "ann@example.org"


def test_wrong_password_and_unknown_user_are_the_same_401(api: Api) -> None:
    api.user("ann@example.org")
    wrong = api.client.post(
        "/api/v1/auth/login", json={"email": "ann@example.org", "password": "nope-nope-nope"}
    )
    unknown = api.client.post(
        "/api/v1/auth/login", json={"email": "who@example.org", "password": PASSWORD}
    )
    assert assert_problem(wrong, 401)["detail"] == assert_problem(unknown, 401)["detail"]
    assert "seagrass_session" not in wrong.headers.get("set-cookie", "")
    assert_problem(api.client.get("/api/v1/auth/me"), 401)


def test_cookie_requests_need_the_csrf_header_on_unsafe_methods(api: Api) -> None:
    api.user("ann@example.org")
    csrf = _login(api, "ann@example.org")
    body = assert_problem(api.client.post("/api/v1/projects", json={"name": "P"}), 403)
    assert "CSRF" in body["detail"]
    forged = api.client.post(
        "/api/v1/projects", json={"name": "P"}, headers={"X-CSRF-Token": "0" * 64}
    )
    assert_problem(forged, 403)
    ok = api.client.post("/api/v1/projects", json={"name": "P"}, headers={"X-CSRF-Token": csrf})
    assert ok.status_code == 201
    # Reads need no CSRF token.
    assert api.client.get("/api/v1/projects").status_code == 200


def test_bearer_token_skips_csrf_and_revoked_token_is_refused(api: Api) -> None:
    headers = api.user("bot@example.org")
    assert (
        api.client.post("/api/v1/projects", json={"name": "P"}, headers=headers).status_code == 201
    )
    created = api.client.post("/api/v1/auth/tokens", json={"name": "robot"}, headers=headers)
    assert created.status_code == 201
    token = created.json()["token"]
    assert token.startswith("sgt_") and created.json()["prefix"] == token[:12]
    robot = {"Authorization": f"Bearer {token}"}
    assert api.client.get("/api/v1/auth/me", headers=robot).status_code == 200
    listed = api.client.get("/api/v1/auth/tokens", headers=headers).json()
    assert all("token" not in t for t in listed)  # the secret is shown only once
    revoke = api.client.delete(f"/api/v1/auth/tokens/{created.json()['id']}", headers=headers)
    assert revoke.status_code == 204
    body = assert_problem(api.client.get("/api/v1/auth/me", headers=robot), 401)
    assert "revoked" in body["detail"]
    assert api.client.get("/api/v1/auth/me", headers=robot).headers["www-authenticate"] == "Bearer"


def test_malformed_authorization_headers(api: Api) -> None:
    for value in ["Basic abc", "Bearer", "Bearer    ", "sgt_only", "Bearer ' OR 1=1 --"]:
        assert_problem(api.client.get("/api/v1/auth/me", headers={"Authorization": value}), 401)


def test_other_users_token_cannot_be_revoked(api: Api) -> None:
    ann = api.user("ann@example.org")
    bob = api.user("bob@example.org")
    token_id = api.client.post("/api/v1/auth/tokens", json={}, headers=ann).json()["id"]
    assert_problem(api.client.delete(f"/api/v1/auth/tokens/{token_id}", headers=bob), 404)


def test_logout_ends_the_session(api: Api) -> None:
    api.user("ann@example.org")
    csrf = _login(api, "ann@example.org")
    session_cookie = api.client.cookies.get("seagrass_session")
    out = api.client.post("/api/v1/auth/logout", headers={"X-CSRF-Token": csrf})
    assert out.status_code == 204
    # Even replaying the old cookie fails: the session row is gone.
    api.client.cookies.set("seagrass_session", session_cookie or "")
    assert_problem(api.client.get("/api/v1/auth/me"), 401)


def test_one_time_login_link(api: Api) -> None:
    admin = api.user("root@example.org", admin=True)
    new = api.client.post("/api/v1/users", json={"email": "new@example.org"}, headers=admin)
    assert new.status_code == 201
    link = api.client.post(f"/api/v1/users/{new.json()['id']}/login-link", headers=admin)
    assert link.status_code == 201
    path = link.json()["url"].split("://", 1)[1].split("/", 1)[1]
    first = api.client.get("/" + path, follow_redirects=False)
    # No password yet: the account screen asks for one.
    assert first.status_code == 303 and first.headers["location"] == "/#/account?set-password"
    me = api.client.get("/api/v1/auth/me").json()
    assert me["email"] == "new@example.org" and me["has_password"] is False
    api.client.cookies.clear()
    spent = api.client.get("/" + path, follow_redirects=False)  # used once only
    assert spent.status_code == 410 and spent.headers["content-type"].startswith("text/html")
    assert "already been used" in spent.text and 'href="/#/login"' in spent.text


def test_only_site_admins_manage_users(api: Api) -> None:
    ann = api.user("ann@example.org")
    assert_problem(api.client.get("/api/v1/users", headers=ann), 403)
    assert_problem(
        api.client.post("/api/v1/users", json={"email": "x@example.org"}, headers=ann), 403
    )
    admin = api.user("root@example.org", admin=True)
    dup = api.client.post("/api/v1/users", json={"email": "ann@example.org"}, headers=admin)
    assert_problem(dup, 409)
    bad = api.client.post("/api/v1/users", json={"email": "not-an-email"}, headers=admin)
    assert_problem(bad, 422)


def test_passwords_are_stored_as_argon2_hashes(api: Api) -> None:
    api.user("ann@example.org")
    with api.app.state.sessionmaker() as session:
        user = service.get_user_by_email(session, "ann@example.org")
        assert user is not None and user.password_hash is not None
        assert user.password_hash.startswith("$argon2") and PASSWORD not in user.password_hash


def test_non_ascii_csrf_header_is_403_not_500(api: Api) -> None:
    api.user("ann@example.org")
    _login(api, "ann@example.org")
    response = api.client.post(
        "/api/v1/projects",
        json={"name": "P"},
        headers={"X-CSRF-Token": "é\xff".encode("latin-1")},
    )
    assert_problem(response, 403)


def test_logout_with_a_stale_cookie_still_clears_it(api: Api) -> None:
    api.client.cookies.set("seagrass_session", "no-such-session")
    response = api.client.post("/api/v1/auth/logout")
    assert response.status_code == 204
    assert any(
        c.startswith('seagrass_session=""') or "Max-Age=0" in c
        for c in response.headers.get_list("set-cookie")
    )
    # A live session still needs the CSRF token to be ended (no forced logout by CSRF).
    api.user("ann@example.org")
    csrf = _login(api, "ann@example.org")
    assert_problem(api.client.post("/api/v1/auth/logout"), 403)
    assert api.client.post("/api/v1/auth/logout", headers={"X-CSRF-Token": csrf}).status_code == 204


def test_failed_logins_are_limited_per_account_and_address(api: Api) -> None:
    api.user("ann@example.org")
    api.user("bob@example.org")
    throttle = api.app.state.login_throttle
    now = [1000.0]
    throttle.pair.clock = throttle.account.clock = lambda: now[0]
    wrong = {"email": "ann@example.org", "password": "not the password"}
    for _ in range(int(throttle.pair.burst)):
        assert_problem(api.client.post("/api/v1/auth/login", json=wrong), 401)
    # Past the burst even the right password waits, from this address, and says how long.
    right = {"email": "ann@example.org", "password": PASSWORD}
    refused = api.client.post("/api/v1/auth/login", json=right)
    problem = assert_problem(refused, 429)
    assert "too many failed logins" in problem["detail"]
    assert int(refused.headers["retry-after"]) >= 1
    # Another account from the same address is not held back.
    other = {"email": "bob@example.org", "password": PASSWORD}
    assert api.client.post("/api/v1/auth/login", json=other).status_code == 200
    now[0] += 60  # tokens refill at the configured rate
    assert api.client.post("/api/v1/auth/login", json=right).status_code == 200


def test_successful_logins_are_not_limited_and_purge_expired_sessions(api: Api) -> None:
    import datetime as dt

    from app.auth.models import BrowserSession, User
    from app.db import utcnow

    api.user("ann@example.org")
    with api.app.state.sessionmaker() as session:
        user = session.query(User).filter_by(email="ann@example.org").one()
        session.add(
            BrowserSession(
                user_id=user.id, token_hash="0" * 64, expires_at=utcnow() - dt.timedelta(days=1)
            )
        )
        session.commit()
    for _ in range(int(api.app.state.login_throttle.pair.burst) + 2):
        _login(api, "ann@example.org")
    with api.app.state.sessionmaker() as session:
        hashes = [s.token_hash for s in session.query(BrowserSession)]
    assert "0" * 64 not in hashes and len(hashes) >= 1
