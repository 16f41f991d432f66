"""Fixtures for the service tests: the app on SQLite and on PostgreSQL, users, tokens.

Every API test runs twice, once per database. PostgreSQL gets one random-named database
per test session (created on the `test` server, dropped afterwards), emptied between
tests; SQLite gets a fresh file per test copied from one migrated template.
"""

from __future__ import annotations

import secrets
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psycopg
import pytest
from argon2 import PasswordHasher
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy import MetaData, text
from sqlalchemy.engine import make_url

from app import migrate
from app.auth import service as auth_service
from app.auth.models import Membership
from app.config import Settings
from app.db import create_db_engine
from app.main import create_app
from app.queue import get_queue_client
from tests.support.factories import SurveyProject, make_project

PASSWORD = "correct horse battery"


@pytest.fixture(autouse=True)
def cheap_password_hashing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Argon2 at minimal cost: the real parameters take ~0.1 s per hash on these CPUs."""
    monkeypatch.setattr(
        auth_service, "_hasher", PasswordHasher(time_cost=1, memory_cost=64, parallelism=1)
    )


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("sqlite-template") / "template.db"
    migrate.upgrade(f"sqlite:///{path}")
    engine = create_db_engine(f"sqlite:///{path}")
    with engine.connect() as connection:
        # Fold the WAL into the main file so a plain copy carries everything.
        connection.execute(text("PRAGMA wal_checkpoint(TRUNCATE)"))
    engine.dispose()
    return path


@pytest.fixture(scope="session")
def postgres_database(postgres_url: str) -> Iterator[str]:
    name = f"seagrass_test_{secrets.token_hex(4)}"
    admin_url = make_url(postgres_url).set(drivername="postgresql")
    dsn = admin_url.render_as_string(hide_password=False)
    with psycopg.connect(dsn, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    url = make_url(postgres_url).set(database=name).render_as_string(hide_password=False)
    try:
        migrate.upgrade(url)
        yield url
    finally:
        with psycopg.connect(dsn, autocommit=True) as connection:
            connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@dataclass(frozen=True)
class _PgLayout:
    tables: list[str]  # children before parents, so plain DELETEs satisfy every FK
    sequences: list[str]


_pg_layouts: dict[str, _PgLayout] = {}


def _empty_postgres(url: str) -> None:
    # DELETE, not TRUNCATE: TRUNCATE makes new files for every table, which costs far
    # more than emptying the few rows a test leaves behind.
    engine = create_db_engine(url)
    try:
        if url not in _pg_layouts:
            metadata = MetaData()
            metadata.reflect(engine)
            tables = [t.name for t in reversed(metadata.sorted_tables)]
            with engine.connect() as connection:
                sequences = connection.execute(
                    text(
                        "SELECT c.oid::regclass::text FROM pg_class c"
                        " JOIN pg_namespace n ON n.oid = c.relnamespace"
                        " WHERE c.relkind = 'S' AND n.nspname = current_schema()"
                    )
                ).scalars()
                _pg_layouts[url] = _PgLayout(
                    tables=[t for t in tables if t != "alembic_version"],
                    sequences=list(sequences),
                )
        layout = _pg_layouts[url]
        with engine.begin() as connection:
            for table in layout.tables:
                connection.execute(text(f'DELETE FROM "{table}"'))
            # Ids start at 1 again, as after TRUNCATE ... RESTART IDENTITY.
            if layout.sequences:
                connection.execute(
                    text(
                        "SELECT setval(CAST(s AS regclass), 1, false)"
                        " FROM unnest(CAST(:names AS text[])) AS s"
                    ),
                    {"names": layout.sequences},
                )
    finally:
        engine.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        path = tmp_path / "seagrass.db"
        shutil.copyfile(request.getfixturevalue("sqlite_template"), path)
        return f"sqlite:///{path}"
    url: str = request.getfixturevalue("postgres_database")
    _empty_postgres(url)
    return url


@pytest.fixture
def settings(database_url: str, tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path,
        database_url=database_url,
        storage_dir=tmp_path / "files",
        secret_key="test-secret",
        max_upload_bytes=2 * 1024 * 1024,
        max_request_bytes=16 * 1024 * 1024,
        # Smaller than an upload request: uploads have their own streamed limits.
        max_body_bytes=1024 * 1024,
        max_image_pixels=20_000_000,
        frontend_dir=tmp_path / "no-frontend",
    )


def new_user(
    app: FastAPI, email: str, *, admin: bool = False, may_create_projects: bool = True
) -> tuple[int, dict[str, str]]:
    """Create a user in ``app``'s database; return their id and Bearer headers for a
    fresh API token of theirs."""
    with app.state.sessionmaker() as session:
        user = auth_service.create_user(
            session, email, PASSWORD, is_admin=admin, may_create_projects=may_create_projects
        )
        _, token = auth_service.create_api_token(session, user, "tests")
        session.commit()
        return user.id, {"Authorization": f"Bearer {token}"}


@dataclass
class Api:
    """The app, a TestClient, and helpers that make users and tokens directly."""

    app: FastAPI
    client: TestClient
    users: dict[str, int] = field(default_factory=dict)

    def user(
        self, email: str, *, admin: bool = False, may_create_projects: bool = True
    ) -> dict[str, str]:
        """Create a user (by default one a site admin let create projects); return
        Bearer headers for a fresh API token of theirs."""
        user_id, headers = new_user(
            self.app, email, admin=admin, may_create_projects=may_create_projects
        )
        self.users[email] = user_id
        return headers

    def project(self, headers: dict[str, str], **body: Any) -> dict[str, Any]:
        response = self.client.post(
            "/api/v1/projects", json={"name": "Survey", **body}, headers=headers
        )
        assert response.status_code == 201, response.text
        return response.json()

    def add_member(self, owner: dict[str, str], project_id: int, email: str, role: str) -> None:
        response = self.client.post(
            f"/api/v1/projects/{project_id}/members",
            json={"email": email, "role": role},
            headers=owner,
        )
        assert response.status_code == 201, response.text


def app_with(settings: Settings, **update: Any) -> Iterator[Api]:
    """An app on ``settings`` with ``update`` applied and its client; the engine is
    disposed when the generator ends."""
    app = create_app(settings.model_copy(update=update))
    with TestClient(app) as client:
        yield Api(app=app, client=client)
    app.state.engine.dispose()


@pytest.fixture
def api(settings: Settings) -> Iterator[Api]:
    yield from app_with(settings)


@dataclass
class JobsEnv:
    """The app with a real embedded-broker queue client (message files in a temp folder)
    and the owner's project of tagged synthetic photos."""

    api: Api
    owner: dict[str, str]
    survey: SurveyProject
    broker_dir: Path

    @property
    def base(self) -> str:
        return f"/api/v1/projects/{self.survey.project_id}"

    def messages(self) -> list[Path]:
        return sorted((self.broker_dir / "messages").glob("*.msg"))


@pytest.fixture
def jobs_env(api: Api, tmp_path: Path) -> Iterator[JobsEnv]:
    broker_dir = tmp_path / "broker"
    api.app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=broker_dir))
    owner = api.user("owner@example.org")
    api.project(owner)  # the synthetic project below is the owner's second
    with api.app.state.sessionmaker() as session:
        survey = make_project(session, api.app.state.storage, tmp_path, images=4)
        # Hand the synthetic project to the API user: same rows, owner's membership.
        session.add(
            Membership(
                project_id=survey.project_id, user_id=api.users["owner@example.org"], role="admin"
            )
        )
        session.commit()
    yield JobsEnv(api=api, owner=owner, survey=survey, broker_dir=broker_dir)


def assert_problem(response: Any, status: int) -> dict[str, Any]:
    """The response is an RFC 9457 problem with a request id, and the status given."""
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    body: dict[str, Any] = response.json()
    assert body["status"] == status
    assert body["title"] and isinstance(body["detail"], str) and body["detail"]
    assert body["request_id"] == response.headers["x-request-id"]
    return body
