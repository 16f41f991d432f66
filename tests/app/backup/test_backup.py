"""Backups restore into a fresh installation exactly: every row, every file's checksum,
on SQLite and PostgreSQL, into a folder and into S3; later backups copy only what is new."""

from __future__ import annotations

import secrets
from collections.abc import Callable
from pathlib import Path

from fastapi.testclient import TestClient

from app.backup import service
from app.backup.target import BackupTarget, open_target
from app.config import Settings
from app.main import create_app
from tests.app.backup.conftest import (
    assert_same_installation,
    installation_rows,
    s3_settings,
    seed,
)
from tests.app.conftest import Api
from tests.app.helpers import png_bytes
from tests.support.s3server import S3Server


def test_backup_restores_every_row_and_file(
    seeded: Api,
    settings: Settings,
    backup_location: Callable[[Settings], BackupTarget],
    empty_installation: Callable[..., Settings],
) -> None:
    settings.secret_key_file.write_text("kept-secret")
    manifest = service.take_backup(settings, backup_location(settings))
    assert manifest.revision and manifest.counts["images"] == 6
    roles = sorted({f.role for f in manifest.files})
    assert roles == ["artefact", "bundle", "image"]
    assert all(f.sha256 == f.key and f.size > 0 for f in manifest.files)

    restored = empty_installation(settings.database_url)
    target = backup_location(restored)
    assert service.verify_snapshot(target, manifest) == []
    service.restore(restored, target)
    assert_same_installation(settings, restored)
    assert restored.secret_key_file.read_text() == "kept-secret"


def test_second_backup_copies_only_new_files(
    seeded: Api,
    settings: Settings,
    backup_location: Callable[[Settings], BackupTarget],
    empty_installation: Callable[..., Settings],
) -> None:
    api = seeded
    target = backup_location(settings)
    first = service.take_backup(settings, target)
    assert first.reused_objects == 0 and first.copied_objects == len(first.files)
    headers = api.user("late@example.org", admin=True)
    project_id = installation_rows(settings)["projects"][0]["id"]
    response = api.client.post(
        f"/api/v1/projects/{project_id}/images",
        files=[("files", ("late.png", png_bytes(64, 48, (1, 2, 3)), "image/png"))],
        headers=headers,
    )
    assert response.status_code == 200, response.text
    second = service.take_backup(settings, target)
    assert second.copied_objects == 1  # the new photo; the database dump is not a file
    assert second.reused_objects == len(first.files)
    assert target.snapshot_ids() == sorted([first.id, second.id])

    older = empty_installation(settings.database_url)
    service.restore(older, backup_location(older), first.id)
    assert installation_rows(older)["images"] == installation_rows(settings)["images"][:-1]
    newest = empty_installation(settings.database_url)
    service.restore(newest, backup_location(newest))
    assert_same_installation(settings, newest)


def test_an_installation_on_s3_restores_onto_s3(
    settings: Settings,
    tmp_path: Path,
    s3_server: S3Server,
    empty_installation: Callable[..., Settings],
) -> None:
    bucket = s3_server.make_bucket(f"live-{secrets.token_hex(4)}")
    extra = s3_settings(s3_server)
    source = settings.model_copy(update={"storage_url": f"s3://{bucket}/live", **extra})
    app = create_app(source)
    with TestClient(app) as client:
        seed(Api(app=app, client=client), tmp_path)
    app.state.engine.dispose()
    service.take_backup(source, open_target(str(tmp_path / "backups"), source))
    restored = empty_installation(
        settings.database_url, storage_url=f"s3://{bucket}/restored", **extra
    )
    service.restore(restored, open_target(str(tmp_path / "backups"), restored))
    assert_same_installation(source, restored)
