"""The application factory: the web UI at /, the secret key kept beside the data."""

from __future__ import annotations

import importlib
from pathlib import Path

from fastapi.testclient import TestClient

from app import api
from app.config import Settings
from app.main import create_app
from tests.app.conftest import assert_problem


def test_frontend_served_at_root_without_shadowing_the_api(
    settings: Settings, tmp_path: Path
) -> None:
    frontend = tmp_path / "ui"
    frontend.mkdir()
    (frontend / "index.html").write_text("<!doctype html><title>Seagrass</title>")
    app = create_app(settings.model_copy(update={"frontend_dir": frontend}))
    with TestClient(app) as client:
        page = client.get("/")
        assert page.status_code == 200 and "<title>Seagrass</title>" in page.text
        assert client.get("/healthz").json() == {"status": "ok"}
        assert_problem(client.get("/api/v1/nothing-here"), 404)
        assert_problem(client.get("/missing.js"), 404)
    app.state.engine.dispose()


def test_secret_key_is_created_once_and_reused(settings: Settings) -> None:
    unset = settings.model_copy(update={"secret_key": ""})
    first = create_app(unset)
    second = create_app(unset)
    key = first.state.settings.secret_key
    assert len(key) == 64 and second.state.settings.secret_key == key
    path = Path(unset.storage_dir).parent / "secret_key"
    assert path.read_text().strip() == key and (path.stat().st_mode & 0o077) == 0
    for app in (first, second):
        app.state.engine.dispose()


def test_every_domain_router_is_mounted() -> None:
    # Routers are imported by name in app.api; a views module left out of ROUTERS would
    # serve nothing without any error.
    app_dir = Path(api.__file__).parent
    views = sorted(
        ".".join(path.relative_to(app_dir.parent).with_suffix("").parts)
        for path in app_dir.glob("*/*views.py")
        if "\nrouter = " in path.read_text()
    )
    assert views and len(views) == len(api.ROUTERS)
    mounted = {id(router) for router in api.ROUTERS}
    for name in views:
        assert id(importlib.import_module(name).router) in mounted, name
