"""The content security policy lets the map's tile server in, and nothing else; every
response carries the security headers, the ones made outside the app's middleware too."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.config import Settings
from app.headers import CONTENT_SECURITY_POLICY, SECURITY_HEADERS, content_security_policy
from tests.app.conftest import Api, assert_problem


def test_tile_origin_is_the_only_extra_image_source() -> None:
    assert content_security_policy("") == CONTENT_SECURITY_POLICY
    csp = content_security_policy("https://tile.example.org/{z}/{x}/{y}.png")
    assert "img-src 'self' https://tile.example.org data: blob:" in csp
    assert "script-src 'self';" in csp and "connect-src 'self';" in csp


@pytest.mark.parametrize("bad", ["javascript:alert(1)", "tile.example.org/{z}", "https://a b/"])
def test_a_tile_url_must_be_http(bad: str) -> None:
    with pytest.raises(ValidationError):
        Settings(map_tile_url=bad)


def test_a_body_past_the_limit_is_refused_with_the_security_headers(api: Api) -> None:
    # Starlette's own 413 (and the request-id layer's rewrite of it) sits outside the
    # app's middleware: the headers must wrap the whole stack.
    owner = api.user("owner@example.org")
    too_big = b'{"name": "' + b"x" * (2 * 1024 * 1024) + b'"}'
    response = api.client.post(
        "/api/v1/projects",
        content=too_big,
        headers={**owner, "Content-Type": "application/json"},
    )
    assert_problem(response, 413)
    for name, value in SECURITY_HEADERS:
        assert response.headers[name.decode()] == value.decode()
