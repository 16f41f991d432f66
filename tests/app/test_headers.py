"""The content security policy lets the map's tile server in, and nothing else."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.config import Settings
from app.headers import CONTENT_SECURITY_POLICY, content_security_policy


def test_tile_origin_is_the_only_extra_image_source() -> None:
    assert content_security_policy("") == CONTENT_SECURITY_POLICY
    csp = content_security_policy("https://tile.example.org/{z}/{x}/{y}.png")
    assert "img-src 'self' https://tile.example.org data: blob:" in csp
    assert "script-src 'self';" in csp and "connect-src 'self';" in csp


@pytest.mark.parametrize("bad", ["javascript:alert(1)", "tile.example.org/{z}", "https://a b/"])
def test_a_tile_url_must_be_http(bad: str) -> None:
    with pytest.raises(ValidationError):
        Settings(map_tile_url=bad)
