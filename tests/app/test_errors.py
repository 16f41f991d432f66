"""Errors are RFC 9457 problem+json with a request id; unhandled errors too."""

from __future__ import annotations

import json
import logging

import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy.exc import OperationalError

from app.errors import JsonFormatter
from app.main import create_app
from tests.app.conftest import Api, assert_problem


def test_problem_shape_for_404_422_401_and_405(api: Api) -> None:
    assert_problem(api.client.get("/api/v1/no-such-thing"), 404)
    assert_problem(api.client.get("/api/v1/projects"), 401)
    headers = api.user("ann@example.org")
    body = assert_problem(
        api.client.post("/api/v1/projects", json={"name": 5}, headers=headers), 422
    )
    assert body["errors"] and body["errors"][0]["loc"] == ["body", "name"]
    assert body["instance"] == "/api/v1/projects"
    bad_json = api.client.post(
        "/api/v1/projects",
        content=b"{nope",
        headers={**headers, "Content-Type": "application/json"},
    )
    assert_problem(bad_json, 422)
    assert_problem(api.client.get("/api/v1/projects/not-a-number", headers=headers), 422)
    assert_problem(api.client.put("/api/v1/projects", headers=headers), 405)


def test_request_id_is_echoed_or_generated(api: Api) -> None:
    mine = api.client.get("/healthz", headers={"X-Request-ID": "trace-123"})
    assert mine.headers["x-request-id"] == "trace-123"
    hostile = api.client.get("/healthz", headers={"X-Request-ID": "a\tb<script>"})
    assert hostile.headers["x-request-id"] != "a\tb<script>"
    assert len(hostile.headers["x-request-id"]) == 16


def test_unhandled_error_is_a_500_problem_without_internals(settings: object) -> None:
    app = create_app(settings)  # type: ignore[arg-type]

    @app.get("/boom")
    def boom() -> None:
        raise RuntimeError("secret internal detail")

    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/boom")
    body = assert_problem(response, 500)
    assert "secret" not in response.text and "request id" in body["detail"]
    app.state.engine.dispose()


def test_json_log_lines() -> None:
    record = logging.LogRecord("app.request", logging.INFO, __file__, 1, "request", None, None)
    record.status = 200
    line = json.loads(JsonFormatter().format(record))
    assert line["message"] == "request" and line["status"] == 200 and "request_id" in line


def test_openapi_documents_every_route(api: Api) -> None:
    schema = api.client.get("/api/v1/openapi.json").json()
    paths = schema["paths"]
    upload = paths["/api/v1/projects/{project_id}/images"]["post"]
    assert "multipart/form-data" in upload["requestBody"]["content"]
    mine = {"auth", "projects", "images", "labels"}
    for path, methods in paths.items():
        for method, operation in methods.items():
            if not mine & set(operation.get("tags", [])):
                continue  # other domains test their own routes
            ok = [code for code in operation["responses"] if code[0] in "23"]
            assert ok, f"{method} {path} documents no success response"
            if path.startswith("/api/v1") and "404" in operation["responses"]:
                content = operation["responses"]["404"]["content"]
                assert "application/problem+json" in content


@pytest.mark.parametrize("path", ["/healthz", "/api/docs"])
def test_health_and_docs(api: Api, path: str) -> None:
    assert api.client.get(path).status_code == 200


def test_oversized_json_body_is_413(api: Api) -> None:
    headers = api.user("ann@example.org")
    limit = api.app.state.settings.max_body_bytes
    huge = b'{"name": "' + b"x" * (limit + 10) + b'"}'
    response = api.client.post(
        "/api/v1/projects", content=huge, headers={**headers, "Content-Type": "application/json"}
    )
    assert_problem(response, 413)


def test_nul_bytes_and_huge_ids_are_client_errors(api: Api) -> None:
    headers = api.user("ann@example.org")
    pid = api.project(headers)["id"]
    for name in ["bad\x00name", "\x00"]:
        response = api.client.post("/api/v1/projects", json={"name": name}, headers=headers)
        assert response.status_code in (201, 422)  # SQLite stores NUL; PostgreSQL cannot
        assert response.status_code == 201 or assert_problem(response, 422)
    site = api.client.get(
        f"/api/v1/projects/{pid}/images", params={"site": "a\x00b"}, headers=headers
    )
    assert site.status_code in (200, 422)
    for path in [f"/api/v1/images/{2**40}", f"/api/v1/projects/{2**63}", "/api/v1/images/-1"]:
        assert_problem(api.client.get(path, headers=headers), 422)
    bulk = api.client.post(
        f"/api/v1/projects/{pid}/image-labels",
        json={"items": [{"image_id": 2**70, "label": 1}]},
        headers=headers,
    )
    assert_problem(bulk, 422)
    login = api.client.post("/api/v1/auth/login", json={"email": "a\x00@x", "password": "x" * 9})
    assert login.status_code in (401, 422)


class _PgError(Exception):
    """Stands in for a psycopg error: the handler reads only ``sqlstate``."""

    def __init__(self, message: str, sqlstate: str | None) -> None:
        super().__init__(message)
        self.sqlstate = sqlstate


def test_database_down_answers_503_with_retry_after(settings: object) -> None:
    """A database that is down or restarting is a reason to retry, not a server bug."""
    app = create_app(settings)  # type: ignore[arg-type]
    causes = {
        "shutdown": _PgError("terminating connection due to administrator command", "57P01"),
        "starting": _PgError("the database system is starting up", "57P03"),
        "lost": _PgError("server closed the connection unexpectedly", "08006"),
        "refused": psycopg.OperationalError("connection refused"),
        "locked": Exception("database is locked"),
    }

    @app.get("/db/{cause}")
    def db(cause: str) -> None:
        raise OperationalError("SELECT 1", {}, causes[cause])

    @app.get("/invalidated")
    def invalidated() -> None:
        raise OperationalError("SELECT 1", {}, Exception("gone"), connection_invalidated=True)

    @app.get("/other")
    def other() -> None:
        raise OperationalError("SELECT 1", {}, _PgError("division by zero", "22012"))

    with TestClient(app, raise_server_exceptions=False) as client:
        for path in [*(f"/db/{c}" for c in causes), "/invalidated"]:
            response = client.get(path)
            body = assert_problem(response, 503)
            assert response.headers["Retry-After"] == "5", path
            assert "retry" in body["detail"] and "nothing was saved" in body["detail"], path
        assert_problem(client.get("/other"), 500)
    app.state.engine.dispose()


def test_other_database_errors_stay_500_problems_without_internals(settings: object) -> None:
    """Only a full disk is 507; any other operational error is a plain 500."""
    app = create_app(settings)  # type: ignore[arg-type]

    @app.get("/db-down")
    def db_down() -> None:
        raise OperationalError("SELECT 1", {}, Exception("connection to 10.0.0.5 refused"))

    @app.get("/db-full")
    def db_full() -> None:
        raise OperationalError("INSERT", {}, Exception("database or disk is full"))

    with TestClient(app, raise_server_exceptions=False) as client:
        down = client.get("/db-down")
        full = client.get("/db-full")
    assert "10.0.0.5" not in down.text and "request id" in assert_problem(down, 500)["detail"]
    assert "database's disk is full" in assert_problem(full, 507)["detail"]
    app.state.engine.dispose()
