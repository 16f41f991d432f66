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
from sqlalchemy import Integer, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from app import migrate
from app.auth.models import User
from app.db import create_db_engine, make_sessionmaker
from app.images.models import Image
from app.jobs.models import Job, inputs_key
from app.labels.models import PatchLabel
from app.models import load_all_models
from app.modelversions.models import ModelVersion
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
            user = _owner(session)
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


# ------------------------------------------------------------------ ids never reused

IDS_REVISION = "0013_ids_never_reused"
PATCH_CELLS = 4


def _revision_before(revision: str) -> str:
    from alembic.script import ScriptDirectory

    found = ScriptDirectory.from_config(migrate.alembic_config("sqlite://")).get_revision(revision)
    assert found is not None and isinstance(found.down_revision, str)
    return found.down_revision


def _owner(session: Session) -> User:
    user = User(email="owner@example.org", display_name="owner")
    session.add(user)
    session.flush()
    return user


def _image(project_id: int, sha256: str) -> Image:
    return Image(
        project_id=project_id,
        sha256=sha256,
        original_filename=f"{sha256[:8]}.jpg",
        width=8,
        height=8,
        size_bytes=1,
        mime="image/jpeg",
    )


def _seed(url: str) -> dict[str, int]:
    """A user, two projects, images with patch labels, three model versions and jobs;
    returns the newest model version, image and job ids."""
    engine = create_db_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            user = _owner(session)
            projects = [
                Project(name=name, classes=[], prompts={}, created_by=user.id) for name in "AB"
            ]
            session.add_all(projects)
            session.flush()
            images = [_image(projects[i % 2].id, f"{i:064x}") for i in range(3)]
            session.add_all(images)
            session.flush()
            for cell in range(PATCH_CELLS):
                session.add(
                    PatchLabel(image_id=images[0].id, row=cell, col=0, label=1, source="human")
                )
            versions = [ModelVersion(project_id=projects[1].id, kind="seafeats") for _ in range(3)]
            session.add_all(versions)
            session.add_all(Job(project_id=projects[0].id, kind="predict") for _ in range(2))
            session.commit()
            return {
                "model_versions": versions[-1].id,
                "images": images[-1].id,
                "jobs": int(session.scalar(text("SELECT MAX(id) FROM jobs"))),
            }
    finally:
        engine.dispose()


def _delete_newest_and_insert(url: str, newest: dict[str, int]) -> dict[str, int]:
    """Delete the newest model version, image and job; insert one of each; their ids."""
    engine = create_db_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            project_id = int(session.scalar(text("SELECT MIN(id) FROM projects")))
            for table, newest_id in newest.items():
                session.execute(text(f"DELETE FROM {table} WHERE id = :id"), {"id": newest_id})
            session.commit()
            version = ModelVersion(project_id=project_id, kind="seafeats")
            image = _image(project_id, "f" * 64)
            job = Job(project_id=project_id, kind="predict")
            session.add_all([version, image, job])
            session.commit()
            return {"model_versions": version.id, "images": image.id, "jobs": job.id}
    finally:
        engine.dispose()


def _count(url: str, table: str) -> int:
    engine = create_db_engine(url)
    try:
        with engine.connect() as connection:
            return int(connection.execute(text(f"SELECT COUNT(*) FROM {table}")).scalar_one())
    finally:
        engine.dispose()


def test_every_integer_id_table_never_reuses_ids_on_sqlite() -> None:
    """Fresh databases (create_all) get AUTOINCREMENT on every table with an integer id."""
    for table in load_all_models().sorted_tables:
        keys = list(table.primary_key.columns)
        if len(keys) == 1 and isinstance(keys[0].type, Integer) and not keys[0].foreign_keys:
            assert table.dialect_options["sqlite"]["autoincrement"], table.name


def test_deleted_newest_row_id_is_not_reused(empty_database: str) -> None:
    """A deleted model version, image or job never lends its id to the next insert."""
    migrate.upgrade(empty_database)
    newest = _seed(empty_database)
    again = _delete_newest_and_insert(empty_database, newest)
    assert {table: again[table] > newest[table] for table in newest} == dict.fromkeys(newest, True)


@pytest.mark.parametrize("mark_known", [True, False], ids=["mark-kept", "no-mark"])
def test_ids_migration_keeps_rows_and_the_high_water_mark(
    empty_database: str, mark_known: bool
) -> None:
    """Upgrading over the revision without AUTOINCREMENT keeps every row (children of
    the rebuilt parents too) and continues after the largest id SQLite knows of: the
    kept sequence (a deleted newest id stays used) or, with none, the largest row."""
    migrate.upgrade(empty_database)
    newest = _seed(empty_database)
    engine = create_db_engine(empty_database)
    try:
        with engine.begin() as connection:
            connection.execute(
                text("DELETE FROM model_versions WHERE id = :id"), {"id": newest["model_versions"]}
            )
        migrate.downgrade(empty_database, _revision_before(IDS_REVISION))
        sqlite = engine.dialect.name == "sqlite"
        if sqlite:
            with engine.connect() as connection:
                schema = connection.execute(
                    text("SELECT sql FROM sqlite_master WHERE name = 'model_versions'")
                ).scalar_one()
            assert "AUTOINCREMENT" not in schema
            if not mark_known:
                with engine.begin() as connection:
                    connection.execute(text("DELETE FROM sqlite_sequence"))
        migrate.upgrade(empty_database)
        if sqlite:
            with engine.connect() as connection:
                plain = connection.execute(
                    text(
                        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE"
                        " 'sqlite_%' AND name NOT IN ('alembic_version', 'worker_heartbeats',"
                        " 'retraining_policies') AND sql NOT LIKE '%AUTOINCREMENT%'"
                    )
                ).all()
            assert plain == []
    finally:
        engine.dispose()
    counts = {t: _count(empty_database, t) for t in ("projects", "images", "patch_labels", "jobs")}
    assert counts == {"projects": 2, "images": 3, "patch_labels": PATCH_CELLS, "jobs": 2}
    assert _count(empty_database, "model_versions") == 2
    again = _delete_newest_and_insert(
        empty_database, {"images": newest["images"], "jobs": newest["jobs"]}
    )
    assert again["images"] > newest["images"] and again["jobs"] > newest["jobs"]
    # The model version deleted before the migration: SQLite knows its id only from the
    # kept mark; a PostgreSQL sequence always does.
    expected = newest["model_versions"] + (1 if mark_known or not sqlite else 0)
    assert again["model_versions"] == expected
    assert _diff(empty_database) == []
