"""What a restore refuses, and says why: a target that is not empty, a damaged or
missing object (nothing is restored), an unknown or malformed snapshot, a manifest from
a newer version, the wrong kind of database, a location that is neither a folder nor
S3. And what it does with an older backup: migrates it to this version."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
from alembic.script import ScriptDirectory

from app import migrate
from app.backup import service
from app.backup.database import database_is_empty
from app.backup.target import BackupError, LocalTarget, open_target
from app.config import Settings
from app.storage import get_storage
from tests.app.backup.conftest import assert_same_installation, installation_rows, seed
from tests.app.conftest import Api


@pytest.fixture
def backed_up(api: Api, settings: Settings, tmp_path: Path) -> LocalTarget:
    seed(api, tmp_path)
    target = open_target(str(tmp_path / "backups"), settings)
    assert isinstance(target, LocalTarget)
    service.take_backup(settings, target)
    return target


def _manifest_path(target: LocalTarget) -> Path:
    return target.root / "manifests" / f"{target.snapshot_ids()[-1]}.json"


def test_refuses_a_target_that_is_not_empty(
    backed_up: LocalTarget, settings: Settings, empty_installation: Callable[..., Settings]
) -> None:
    with pytest.raises(BackupError, match="already has tables"):
        service.restore(settings, backed_up)
    files_only = empty_installation(settings.database_url)
    get_storage(files_only).put_bytes(b"someone else's file")
    with pytest.raises(BackupError, match="file store already holds files"):
        service.restore(files_only, backed_up)
    secret = empty_installation(settings.database_url)
    settings.secret_key_file.write_text("x")
    service.take_backup(settings, backed_up)
    secret.data_dir.mkdir(parents=True)
    secret.secret_key_file.write_text("another installation's")
    with pytest.raises(BackupError, match="data folder already has secret_key"):
        service.restore(secret, backed_up)
    assert secret.secret_key_file.read_text() == "another installation's"


def test_a_damaged_file_restores_nothing_and_names_it(
    backed_up: LocalTarget, settings: Settings, empty_installation: Callable[..., Settings]
) -> None:
    manifest = backed_up.read_manifest()
    image = next(f for f in manifest.files if f.role == "image")
    path = backed_up.objects.path_for(image.key)
    path.write_bytes(b"bit rot" + path.read_bytes()[7:])
    bundle = next(f for f in manifest.files if f.role == "bundle")
    backed_up.objects.delete(bundle.key)
    problems = service.verify_snapshot(backed_up, manifest)
    assert len(problems) == 2
    assert any(image.key in p and "checksum" in p for p in problems)
    assert any(bundle.key in p and "missing" in p for p in problems)
    restored = empty_installation(settings.database_url)
    with pytest.raises(BackupError) as refused:
        service.restore(restored, backed_up)
    message = str(refused.value)
    assert image.key in message and bundle.key in message and "Nothing was restored" in message
    assert list(get_storage(restored).iter_keys()) == []
    assert database_is_empty(restored.database_url)


def test_unknown_malformed_and_newer_snapshots(
    backed_up: LocalTarget, settings: Settings, empty_installation: Callable[..., Settings]
) -> None:
    restored = empty_installation(settings.database_url)
    with pytest.raises(BackupError, match=r"no snapshot 20200101T000000\.000000Z-abcdef"):
        service.restore(restored, backed_up, "20200101T000000.000000Z-abcdef")
    with pytest.raises(BackupError, match="is not a snapshot id"):
        service.restore(restored, backed_up, "../../etc/passwd")
    path = _manifest_path(backed_up)
    manifest = json.loads(path.read_text())
    path.write_text(json.dumps({**manifest, "revision": "9999_from_the_future"}))
    with pytest.raises(BackupError, match="does not know"):
        service.restore(restored, backed_up)
    path.write_text(json.dumps({**manifest, "version": 99}))
    with pytest.raises(BackupError, match="newer version"):
        service.restore(restored, backed_up)
    path.write_text(json.dumps({**manifest, "files": "not a list"}))
    with pytest.raises(BackupError, match="damaged or not a seagrass backup"):
        service.restore(restored, backed_up)
    path.write_text(json.dumps({**manifest, "data_files": [
        {"path": "../../outside", "key": "0" * 64, "size": 1, "sha256": "0" * 64}
    ]}))  # fmt: skip
    with pytest.raises(BackupError, match="outside the data folder"):
        service.restore(restored, backed_up)
    assert not (restored.data_dir.parent.parent / "outside").exists()
    assert database_is_empty(restored.database_url)


def test_refuses_another_kind_of_database(
    backed_up: LocalTarget, settings: Settings, empty_installation: Callable[..., Settings]
) -> None:
    other = "postgresql://u@127.0.0.1:1/x" if "sqlite" in settings.database_url else "sqlite://"
    restored = empty_installation(settings.database_url).model_copy(update={"database_url": other})
    with pytest.raises(BackupError, match="restore it into a"):
        service.restore(restored, backed_up)


@pytest.mark.parametrize(
    ("location", "reason"),
    [
        ("", "name a backup location"),
        ("ftp://host/x", "a folder or to s3://"),
        ("s3://", "names no bucket"),
        ("a\0b", "name a backup location"),
    ],
)
def test_refuses_locations_that_are_not_folders_or_s3(
    location: str, reason: str, settings: Settings
) -> None:
    with pytest.raises(BackupError, match=reason):
        open_target(location, settings)


def test_an_empty_location_has_no_backup(settings: Settings, tmp_path: Path) -> None:
    with pytest.raises(BackupError, match="there is no backup in"):
        service.restore(settings, open_target(str(tmp_path / "nothing"), settings))


def test_refuses_a_database_behind_this_version(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(migrate, "head_revision", lambda: "0001_initial")
    with pytest.raises(BackupError, match="run `seagrass db upgrade`"):
        service.take_backup(settings, open_target(str(tmp_path / "b"), settings))


def test_an_older_backup_is_migrated_to_this_version(
    api: Api,
    settings: Settings,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    empty_installation: Callable[..., Settings],
) -> None:
    """A backup made by the previous version (one revision back) restores, then
    migrates to head keeping every row."""
    seed(api, tmp_path)
    head = migrate.head_revision()
    assert head is not None
    script = ScriptDirectory.from_config(migrate.alembic_config("sqlite://"))
    older = script.get_revision(head).down_revision
    assert isinstance(older, str)
    api.app.state.engine.dispose()
    migrate.downgrade(settings.database_url, older)
    target = open_target(str(tmp_path / "backups"), settings)
    with monkeypatch.context() as patch:
        patch.setattr(migrate, "head_revision", lambda: older)
        manifest = service.take_backup(settings, target)
    assert manifest.revision == older
    migrate.upgrade(settings.database_url)
    restored = empty_installation(settings.database_url)
    service.restore(restored, open_target(str(tmp_path / "backups"), restored))
    assert migrate.current_revision(restored.database_url) == head
    assert_same_installation(settings, restored)
    assert installation_rows(restored)["images"]


def test_backup_refuses_a_store_missing_or_damaging_what_the_database_needs(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    survey = seed(api, tmp_path)
    store = get_storage(settings)
    images = {row["id"]: row["sha256"] for row in installation_rows(settings)["images"]}
    lost, damaged = images[survey.image_ids[0]], images[survey.image_ids[1]]
    store.delete(lost)
    path = store.local_path(damaged)
    assert path is not None
    path.write_bytes(b"not the photo")
    target = open_target(str(tmp_path / "backups"), settings)
    with pytest.raises(BackupError) as refused:
        service.take_backup(settings, target)
    message = str(refused.value)
    assert lost in message and damaged in message and "No snapshot was written" in message
    assert target.snapshot_ids() == []
    assert all(key not in (lost, damaged) for key in target.objects.iter_keys())
