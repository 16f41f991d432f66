"""A full disk under the file store or the database: writes raise StorageFull and keep
nothing, uploads answer 507 with a message saying what to do, and everything works
again once space is freed. On a real size-limited filesystem (tmpfs)."""

from __future__ import annotations

import os
import pwd
import secrets
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.engine import make_url

from app import migrate
from app.config import Settings
from app.images.models import Image
from app.main import create_app
from app.storage import LocalStorage, StorageFull
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import png_bytes
from tests.support.small_disk import SmallDisk, small_disk

# Noise does not compress: a photo this size needs this much disk.
PHOTO = png_bytes(64, 48)


@pytest.fixture
def disk(tmp_path: Path) -> Iterator[SmallDisk]:
    with small_disk(tmp_path / "small-disk", "4m") as mounted:
        yield mounted


def test_full_store_raises_storage_full_and_keeps_nothing(disk: SmallDisk) -> None:
    store = LocalStorage(disk.path / "files")
    disk.fill(leave_bytes=64 * 1024)
    big = bytes(range(256)) * 4096  # 1 MiB
    with pytest.raises(StorageFull, match="free some space"):
        store.put_bytes(big)
    with pytest.raises(StorageFull), store.open_writer() as writer:
        for start in range(0, len(big), 65536):
            writer.write(big[start : start + 65536])
        writer.commit()
    with pytest.raises(StorageFull):
        store.put_stream(iter([big]))
    assert list(store.iter_keys()) == [] and list(store.temp_dir.iterdir()) == []
    disk.free()
    stored = store.put_bytes(big)
    assert store.read_bytes(stored.key) == big


def _upload(api: Api, headers: dict[str, str], project_id: int, data: bytes) -> object:
    return api.client.post(
        f"/api/v1/projects/{project_id}/images",
        files=[("files", ("photo.png", data, "image/png"))],
        headers=headers,
    )


def _image_count(api: Api) -> int:
    with api.app.state.sessionmaker() as session:
        return int(session.scalar(select(func.count(Image.id))) or 0)


def _assert_upload_answers_507_until_freed(
    settings: Settings, disk: SmallDisk, reason: str, *, while_full: Callable[[], None]
) -> None:
    """With ``disk`` full an upload answers 507 saying ``reason`` and stores nothing
    (``while_full`` checks more then); once space is freed the same upload is stored."""
    app = create_app(settings)
    with TestClient(app) as client:
        api = Api(app=app, client=client)
        owner = api.user("owner@example.org")
        project = api.project(owner)
        disk.fill()
        body = assert_problem(_upload(api, owner, project["id"], PHOTO), 507)
        assert reason in body["detail"] and "free some space" in body["detail"]
        assert str(disk.path) not in body["detail"]
        assert _image_count(api) == 0
        while_full()
        disk.free()
        response = _upload(api, owner, project["id"], PHOTO)
        assert response.status_code == 200, response.text
        assert response.json()["files"][0]["status"] == "stored"
        assert _image_count(api) == 1
    app.state.engine.dispose()


def test_upload_to_a_full_store_answers_507_and_recovers(
    settings: Settings, disk: SmallDisk
) -> None:
    def no_partial_file() -> None:
        assert disk.files() == []  # nothing left in the store's temp folder

    _assert_upload_answers_507_until_freed(
        settings.model_copy(update={"storage_dir": disk.path / "files"}),
        disk,
        "file store is full",
        while_full=no_partial_file,
    )


def _database_on(url: str, tmp_path: Path) -> Settings:
    return Settings(
        data_dir=tmp_path,
        database_url=url,
        storage_dir=tmp_path / "files",
        secret_key="test-secret",
        frontend_dir=tmp_path / "no-frontend",
    )


def test_upload_when_the_database_disk_is_full_answers_507_and_recovers(
    sqlite_template: Path, tmp_path: Path, disk: SmallDisk
) -> None:
    database = disk.path / "seagrass.db"
    shutil.copyfile(sqlite_template, database)
    _assert_upload_answers_507_until_freed(
        _database_on(f"sqlite:///{database}", tmp_path),
        disk,
        "database's disk is full",
        while_full=lambda: None,
    )


@pytest.fixture
def postgres_on_small_disk(postgres_url: str) -> Iterator[tuple[str, SmallDisk]]:
    """A new PostgreSQL database whose tables live on a small tmpfs (a tablespace): the
    server must run on this machine, as the ``postgres`` user."""
    host = make_url(postgres_url).host
    try:
        server_user = pwd.getpwnam("postgres")
    except KeyError:
        server_user = None
    if host not in ("127.0.0.1", "localhost") or server_user is None:
        pytest.skip("!!! the PostgreSQL server is not local; its disk-full test is NOT run !!!")
    name = f"seagrass_full_{secrets.token_hex(4)}"
    admin = make_url(postgres_url).set(drivername="postgresql")
    dsn = admin.render_as_string(hide_password=False)
    # Outside pytest's private temp folders, which the server's user cannot enter.
    with small_disk(Path(f"/tmp/{name}"), "8m") as disk:
        os.chown(disk.path, server_user.pw_uid, server_user.pw_gid)
        os.chmod(disk.path, 0o700)
        with psycopg.connect(dsn, autocommit=True) as connection:
            connection.execute(f"CREATE TABLESPACE {name} LOCATION '{disk.path}'")
            connection.execute(f'CREATE DATABASE "{name}" TABLESPACE {name}')
        try:
            url = make_url(postgres_url).set(database=name)
            yield url.render_as_string(hide_password=False), disk
        finally:
            disk.free()
            with psycopg.connect(dsn, autocommit=True) as connection:
                connection.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
                connection.execute(f"DROP TABLESPACE IF EXISTS {name}")


@pytest.mark.postgres
def test_upload_when_the_postgres_disk_is_full_answers_507_and_recovers(
    postgres_on_small_disk: tuple[str, SmallDisk], tmp_path: Path
) -> None:
    url, disk = postgres_on_small_disk
    migrate.upgrade(url)
    _assert_upload_answers_507_until_freed(
        _database_on(url, tmp_path), disk, "database's disk is full", while_full=lambda: None
    )
