"""The models and the Alembic migrations agree, and the chain upgrades and downgrades,
on SQLite and on PostgreSQL."""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.engine import make_url

from app import migrate
from app.auth.models import User
from app.db import create_db_engine, make_sessionmaker
from app.jobs.models import Job, inputs_key
from app.models import load_all_models
from app.projects.models import Project


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_database(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'migrate.db'}"
        return
    base: str = request.getfixturevalue("postgres_url")
    name = f"seagrass_migrate_{secrets.token_hex(4)}"
    dsn = make_url(base).set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(dsn, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE "{name}"')
    try:
        yield make_url(base).set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(dsn, autocommit=True) as connection:
            connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _diff(url: str) -> list[object]:
    engine = create_db_engine(url)
    try:
        with engine.connect() as connection:
            context = MigrationContext.configure(connection, opts={"compare_type": True})
            return list(compare_metadata(context, load_all_models()))
    finally:
        engine.dispose()


def _tables(url: str) -> set[str]:
    engine = create_db_engine(url)
    try:
        return set(inspect(engine).get_table_names()) - {"alembic_version"}
    finally:
        engine.dispose()


def test_models_and_migrations_agree(empty_database: str) -> None:
    migrate.upgrade(empty_database)
    assert migrate.current_revision(empty_database) == migrate.head_revision()
    assert _diff(empty_database) == []


def test_upgrade_downgrade_round_trip(empty_database: str) -> None:
    migrate.upgrade(empty_database)
    assert {"users", "projects", "images", "patch_labels", "label_events"} <= _tables(
        empty_database
    )
    migrate.downgrade(empty_database, "base")
    assert _tables(empty_database) == set()
    migrate.upgrade(empty_database)
    assert _diff(empty_database) == []


def test_job_inputs_key_is_filled_for_active_jobs(empty_database: str) -> None:
    """0009 gives queued and running jobs made before it their inputs digest, the one
    the service looks twins up by."""
    migrate.upgrade(empty_database)
    inputs = {"model_version_id": 3, "image_ids": [5, 9], "skip_existing": True}
    engine = create_db_engine(empty_database)
    try:
        with make_sessionmaker(engine)() as session:
            user = User(email="owner@example.org", display_name="owner")
            session.add(user)
            session.flush()
            project = Project(name="p", classes=[], prompts={}, created_by=user.id)
            session.add(project)
            session.flush()
            for state in ("queued", "running", "succeeded"):
                session.add(Job(project_id=project.id, kind="predict", state=state, inputs=inputs))
            session.commit()
        migrate.downgrade(empty_database, "0008_image_folder")
        migrate.upgrade(empty_database)
        with engine.connect() as connection:
            keys = dict(connection.execute(text("SELECT state, inputs_key FROM jobs")).all())
    finally:
        engine.dispose()
    assert keys == {"queued": inputs_key(inputs), "running": inputs_key(inputs), "succeeded": None}


def test_account_limits_migration_keeps_rows_and_allows_nobody(empty_database: str) -> None:
    """0010 gives every existing user no right to create projects (site admins choose
    whom to allow) and every existing login link the sign-in purpose."""
    migrate.upgrade(empty_database, "0009_job_inputs_key")
    engine = create_db_engine(empty_database)
    try:
        with engine.begin() as connection:
            connection.execute(
                text(
                    "INSERT INTO users (email, display_name, is_admin, is_active, created_at)"
                    " VALUES ('ann@example.org', 'ann', false, true, CURRENT_TIMESTAMP)"
                )
            )
            connection.execute(
                text(
                    "INSERT INTO login_links (user_id, token_hash, created_at, expires_at)"
                    " VALUES (1, 'h', CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"
                )
            )
        migrate.upgrade(empty_database)
        with engine.connect() as connection:
            allowed = connection.execute(text("SELECT may_create_projects FROM users")).all()
            purposes = connection.execute(text("SELECT purpose FROM login_links")).all()
    finally:
        engine.dispose()
    assert [bool(a) for (a,) in allowed] == [False]
    assert purposes == [("sign_in",)]


def test_first_revision_is_0001_initial() -> None:
    config = migrate.alembic_config("sqlite://")
    from alembic.script import ScriptDirectory

    script = ScriptDirectory.from_config(config)
    base = [r for r in script.walk_revisions() if r.down_revision is None]
    assert [r.revision for r in base] == ["0001_initial"]
    assert len(script.get_heads()) == 1  # one chain, no branches


def test_sqlite_connections_use_wal_and_foreign_keys(tmp_path: Path) -> None:
    engine = create_db_engine(f"sqlite:///{tmp_path / 'sub' / 'x.db'}")
    try:
        with engine.connect() as connection:
            assert connection.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert connection.execute(text("PRAGMA foreign_keys")).scalar() == 1
            assert connection.execute(text("PRAGMA busy_timeout")).scalar() == 10000
    finally:
        engine.dispose()
