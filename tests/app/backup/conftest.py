"""An installation with realistic content, empty installations to restore into, backup
locations (a folder and an S3 prefix), and the comparison of two installations."""

from __future__ import annotations

import contextlib
import hashlib
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.engine import make_url

from app.auth.models import Membership
from app.backup.database import referenced_files
from app.backup.rows import all_rows
from app.backup.target import BackupTarget, open_target
from app.config import Settings
from app.db import create_db_engine
from app.jobs.models import Job
from app.predictions.models import Prediction
from app.retraining.models import RetrainingPolicy
from app.storage import get_storage
from tests.app.conftest import Api
from tests.support.databases import fresh_postgres_database
from tests.support.factories import COLS, ROWS, SurveyProject, add_model_version, make_project
from tests.support.s3server import S3Server


def seed(api: Api, tmp: Path, *, images: int = 6, reviewed: int = 2) -> SurveyProject:
    """Users, a project of tagged photos with reviewed cells and their history, two model
    versions with bundles, predictions, jobs (one naming an artefact), a policy."""
    owner = api.user("owner@example.org")
    api.user("reviewer@example.org")
    store = api.app.state.storage
    with api.app.state.sessionmaker() as session:
        survey = make_project(session, store, tmp, images=images, reviewed=reviewed)
        session.add(
            Membership(
                project_id=survey.project_id, user_id=api.users["owner@example.org"], role="admin"
            )
        )
        seafeats = add_model_version(session, store, tmp, survey.project_id, status="active")
        add_model_version(session, store, tmp, survey.project_id, kind="seaclip", seed=1)
        artefact = store.put_bytes(b"image,row,col,label\n")
        session.add(
            Job(
                project_id=survey.project_id,
                kind="pseudo_label",
                state="succeeded",
                inputs={"image_ids": survey.image_ids[:2]},
                result={"cells_key": artefact.key, "cells": 6},
            )
        )
        session.add(Job(project_id=survey.project_id, kind="predict", state="queued"))
        probs = [[[0.7, 0.1, 0.1, 0.1]] * COLS] * ROWS
        for image_id in survey.image_ids[:3]:
            session.add(
                Prediction(
                    image_id=image_id,
                    model_version_id=seafeats.id,
                    rows=ROWS,
                    cols=COLS,
                    probs=probs,
                    labels=[[0] * COLS] * ROWS,
                    uncertainty=0.4,
                    margin=0.6,
                )
            )
        session.add(RetrainingPolicy(project_id=survey.project_id, mode="auto", frozen=True))
        session.commit()
    # Cells saved the way the review screen saves them: history and version bumps.
    for image_id in survey.image_ids[:2]:
        cells = [{"row": 0, "col": c, "label": 1 + c % 3} for c in range(COLS)]
        body = {"base_version": 0, "cells": cells}
        response = api.client.put(f"/api/v1/images/{image_id}/cells", json=body, headers=owner)
        assert response.status_code == 200, response.text
    return survey


def installation_rows(settings: Settings) -> dict[str, list[dict[str, Any]]]:
    engine = create_db_engine(settings.database_url)
    try:
        with engine.connect() as connection:
            return all_rows(connection)
    finally:
        engine.dispose()


def installation_files(settings: Settings) -> dict[str, str]:
    """Each file the database refers to: key -> SHA-256 of its bytes in the store."""
    engine = create_db_engine(settings.database_url)
    try:
        with engine.connect() as connection:
            keys = referenced_files(connection)
    finally:
        engine.dispose()
    store = get_storage(settings)
    return {key: hashlib.sha256(store.read_bytes(key)).hexdigest() for key in keys}


def assert_same_installation(source: Settings, restored: Settings) -> None:
    """Every row of every table, and every referenced file's checksum, are equal."""
    expected, got = installation_rows(source), installation_rows(restored)
    assert sorted(got) == sorted(expected)
    for table in expected:
        assert got[table] == expected[table], f"table {table} differs"
    files = installation_files(restored)
    assert files == installation_files(source)
    assert all(key == digest for key, digest in files.items())


@pytest.fixture
def seeded(api: Api, tmp_path: Path) -> Api:
    """The test client of an installation filled by :func:`seed`."""
    seed(api, tmp_path)
    return api


@pytest.fixture
def empty_installation(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[Callable[..., Settings]]:
    """Settings of a new, empty installation with the same kind of database as
    ``database_url`` (and, given ``storage_url``, an S3 store)."""
    with contextlib.ExitStack() as databases:

        def make(database_url: str, **overrides: Any) -> Settings:
            root = tmp_path / f"restored-{secrets.token_hex(3)}"
            if make_url(database_url).get_backend_name() == "sqlite":
                url = f"sqlite:///{root / 'seagrass.db'}"
            else:
                server = request.getfixturevalue("postgres_url")
                url = databases.enter_context(fresh_postgres_database(server, "restore"))
            return Settings(
                data_dir=root, database_url=url, storage_dir=root / "files", **overrides
            )

        yield make


@pytest.fixture(params=["folder", "s3"])
def backup_location(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Callable[[Settings], BackupTarget]:
    """A backup location opened with an installation's settings."""
    if request.param == "folder":
        location = str(tmp_path / "backups")
        return lambda settings: open_target(location, settings)
    server: S3Server = request.getfixturevalue("s3_server")
    bucket = server.make_bucket(f"backups-{secrets.token_hex(4)}")
    s3 = s3_settings(server)

    def opened(settings: Settings) -> BackupTarget:
        return open_target(f"s3://{bucket}/nightly", settings.model_copy(update=s3))

    return opened


def s3_settings(server: S3Server) -> dict[str, Any]:
    env = server.env("unused")
    return {
        "s3_endpoint_url": env["SEAGRASS_S3_ENDPOINT_URL"],
        "s3_region": env["SEAGRASS_S3_REGION"],
        "s3_access_key_id": env["SEAGRASS_S3_ACCESS_KEY_ID"],
        "s3_secret_access_key": env["SEAGRASS_S3_SECRET_ACCESS_KEY"],
    }
