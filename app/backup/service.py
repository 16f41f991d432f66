"""Backups of a running installation, and restores of them into an empty one.

A backup snapshots the database first (see ``app.backup.database``), then copies
exactly the stored files that snapshot refers to (images, model bundles, job
artefacts) and the data folder's own files (secret key, installed weights) into the
backup's content-addressed object store, skipping what an earlier backup stored there
already. Uploads and reviews go on meanwhile: what they add after the snapshot belongs
to the next backup. Thumbnails and display images are not copied; they are rebuilt
from the images on first view.
"""

from __future__ import annotations

import datetime as dt
import secrets
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError

from app import migrate
from app.backup.database import (
    DatabaseSnapshot,
    database_is_empty,
    dialect_of,
    load_postgres,
    snapshot_database,
    sqlite_path,
)
from app.backup.objects import (
    CopyOutcome,
    copy_objects,
    fetch_checked,
    object_checksum,
    store_file,
)
from app.backup.rows import count_rows, reflect
from app.backup.schemas import (
    MANIFEST_VERSION,
    DatabaseDump,
    DatabaseObject,
    DataFile,
    FileEntry,
    FileRole,
    Manifest,
)
from app.backup.target import BackupError, BackupTarget
from app.config import Settings
from app.db import create_db_engine
from app.storage import Storage, get_storage, scratch_root

Say = Callable[[str], None]
# Settings never written into a manifest: secrets, and URLs that may carry passwords.
UNRECORDED_SETTINGS = {
    "secret_key",
    "s3_access_key_id",
    "s3_secret_access_key",
    "database_url",
    "broker_url",
}
SHOWN_KEYS = 10


def _quiet(message: str) -> None:
    return None


def _new_snapshot_id(now: dt.datetime) -> str:
    return f"{now.strftime('%Y%m%dT%H%M%S.%fZ')}-{secrets.token_hex(3)}"


def _shown(keys: list[str]) -> str:
    more = f" and {len(keys) - SHOWN_KEYS} more" if len(keys) > SHOWN_KEYS else ""
    return ", ".join(keys[:SHOWN_KEYS]) + more


def recorded_settings(settings: Settings) -> dict[str, Any]:
    values = settings.model_dump(mode="json", exclude=UNRECORDED_SETTINGS)
    values["database"] = dialect_of(settings.database_url)
    return values


def _data_files(settings: Settings) -> list[tuple[str, Path]]:
    """(path relative to the data folder, file) of the data folder's own files."""
    found = []
    if settings.secret_key_file.is_file():
        found.append((settings.secret_key_file.name, settings.secret_key_file))
    weights = settings.weights_dir
    if weights.is_dir():
        for path in sorted(weights.rglob("*")):
            hidden = any(part.startswith(".") for part in path.relative_to(weights).parts)
            if path.is_file() and not hidden and path.suffix != ".part":
                found.append((path.relative_to(settings.data_dir).as_posix(), path))
    return found


def _check_head(snapshot: DatabaseSnapshot) -> None:
    head = migrate.head_revision()
    if snapshot.revision != head:
        raise BackupError(
            f"the database is at revision {snapshot.revision} but this version of the "
            f"service is at {head}; run `seagrass db upgrade` (or back up with the "
            "version that made the database)"
        )


def _refuse_incomplete(outcome: CopyOutcome, references: dict[str, FileRole]) -> None:
    """Raise when a photo or bundle the snapshot needs was missing or damaged."""
    required = [k for k in outcome.missing if references[k] != "artefact"]
    problems = []
    if required:
        problems.append(
            f"{len(required)} image files or model bundles the database refers to are "
            f"not in the file store ({_shown(required)}): deleted while the backup ran, "
            "or lost; run the backup again, and if they are still missing, the store "
            "has lost them"
        )
    if outcome.damaged:
        problems.append(
            f"{len(outcome.damaged)} stored files do not match their checksum "
            f"({_shown(outcome.damaged)}): the file store is damaged"
        )
    if problems:
        raise BackupError("; ".join(problems) + ". No snapshot was written.")


def take_backup(settings: Settings, target: BackupTarget, say: Say = _quiet) -> Manifest:
    """Write one consistent snapshot of the installation into ``target``."""
    started = time.monotonic()
    store = get_storage(settings)
    scratch = scratch_root(settings)
    scratch.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="seagrass-backup-", dir=scratch) as tmp:
        created_at = dt.datetime.now(dt.UTC)
        snapshot = snapshot_database(settings.database_url, Path(tmp))
        _check_head(snapshot)
        say(f"Database snapshot taken at revision {snapshot.revision}.")
        present = set(target.objects.iter_keys())
        database = []
        for name, path, rows in snapshot.files:
            key, size = store_file(target.objects, path)
            database.append(DatabaseObject(name=name, key=key, size=size, sha256=key, rows=rows))
        references = snapshot.references
        say(f"Copying {len(references)} stored files the snapshot refers to...")
        outcome = copy_objects(store, target.objects, sorted(references), present)
    _refuse_incomplete(outcome, references)
    data_files = []
    for relative, path in _data_files(settings):
        key, size = store_file(target.objects, path)
        data_files.append(DataFile(path=relative, key=key, size=size, sha256=key))
    manifest = Manifest(
        id=_new_snapshot_id(created_at),
        created_at=created_at,
        revision=snapshot.revision,
        database=DatabaseDump(
            dialect=snapshot.dialect,
            method=snapshot.method,
            objects=database,
            sequences=snapshot.sequences,
        ),
        counts=snapshot.counts,
        files=[
            FileEntry(key=k, size=size, sha256=k, role=references[k])
            for k, size in sorted(outcome.sizes.items())
        ],
        missing=[FileEntry(key=k, size=0, sha256=k, role="artefact") for k in outcome.missing],
        data_files=data_files,
        settings=recorded_settings(settings),
        copied_objects=len(outcome.copied),
        reused_objects=outcome.reused,
        seconds=round(time.monotonic() - started, 3),
    )
    target.write_manifest(manifest)
    return manifest


def verify_snapshot(target: BackupTarget, manifest: Manifest) -> list[str]:
    """Every object of the snapshot read back and hashed; the problems found."""
    problems = []
    for what, key, size in manifest.every_object():
        found = object_checksum(target.objects, key)
        if found is None:
            problems.append(f"{what}: missing from the backup")
        elif found != (key, size):
            problems.append(f"{what}: checksum or size does not match the manifest")
    return problems


def _check_restorable(settings: Settings, manifest: Manifest, store: Storage) -> None:
    if manifest.version > MANIFEST_VERSION:
        raise BackupError(
            f"snapshot {manifest.id} was written by a newer version of the service "
            f"(backup format {manifest.version}); restore it with that version or later"
        )
    try:
        ScriptDirectory.from_config(migrate.alembic_config("sqlite://")).get_revision(
            manifest.revision
        )
    except CommandError:
        raise BackupError(
            f"snapshot {manifest.id} holds a database at revision {manifest.revision}, "
            "which this version of the service does not know (it is newer); restore it "
            "with that version or later"
        ) from None
    dialect = dialect_of(settings.database_url)
    if dialect != manifest.database.dialect:
        raise BackupError(
            f"snapshot {manifest.id} holds a {manifest.database.dialect} database; "
            f"restore it into a {manifest.database.dialect} database "
            f"(SEAGRASS_DATABASE_URL names a {dialect} one)"
        )
    if not database_is_empty(settings.database_url):
        raise BackupError(
            "the target database already has tables; a restore needs an empty database "
            "(a new PostgreSQL database, or a SQLite path with no file yet)"
        )
    if next(iter(store.iter_keys()), None) is not None:
        raise BackupError(
            "the target file store already holds files; a restore needs an empty one "
            "(a new data folder, or an empty S3 prefix)"
        )
    existing = [f.path for f in manifest.data_files if (settings.data_dir / f.path).exists()]
    if existing:
        raise BackupError(
            f"the data folder already has {', '.join(existing[:SHOWN_KEYS])}; "
            "restore into an empty data folder"
        )


def _restore_database(settings: Settings, target: BackupTarget, manifest: Manifest) -> None:
    url = settings.database_url
    scratch = scratch_root(settings)
    scratch.mkdir(parents=True, exist_ok=True)
    dump = manifest.database
    if dump.method == "sqlite-file":
        path = sqlite_path(url)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.restoring")
        partial.unlink(missing_ok=True)
        if not fetch_checked(target.objects, dump.objects[0].key, partial):
            raise BackupError(f"the database file of snapshot {manifest.id} is damaged")
        for stale in (path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")):
            stale.unlink(missing_ok=True)  # an empty file, checked above
        partial.replace(path)
    else:
        migrate.upgrade(url, manifest.revision)
        with tempfile.TemporaryDirectory(prefix="seagrass-restore-", dir=scratch) as tmp:
            files = {}
            for item in dump.objects:
                files[item.name] = Path(tmp) / f"{item.name}.jsonl.gz"
                if not fetch_checked(target.objects, item.key, files[item.name]):
                    raise BackupError(f"the dump of table {item.name} is damaged")
            load_postgres(url, files, dump.sequences)
    _check_counts(url, manifest)


def _check_counts(url: str, manifest: Manifest) -> None:
    engine = create_db_engine(url)
    try:
        with engine.connect() as connection:
            counts = {t.name: count_rows(connection, t) for t in reflect(connection)}
    finally:
        engine.dispose()
    if counts != manifest.counts:
        wrong = sorted(
            k
            for k in counts.keys() | manifest.counts.keys()
            if counts.get(k) != manifest.counts.get(k)
        )
        raise BackupError(f"restored row counts differ from the snapshot's in {', '.join(wrong)}")


def _restore_data_files(settings: Settings, target: BackupTarget, manifest: Manifest) -> None:
    for item in manifest.data_files:
        path = (settings.data_dir / item.path).resolve()
        if not path.is_relative_to(settings.data_dir.resolve()) or item.path.startswith("/"):
            raise BackupError(
                f"the manifest names a data file outside the data folder: {item.path}"
            )
        path.parent.mkdir(parents=True, exist_ok=True)
        if not fetch_checked(target.objects, item.key, path):
            raise BackupError(f"data file {item.path} of snapshot {manifest.id} is damaged")


def restore(
    settings: Settings, target: BackupTarget, snapshot_id: str | None = None, say: Say = _quiet
) -> Manifest:
    """Rebuild the installation ``settings`` name, which must be empty, from a
    snapshot; every checksum is verified, and the database is migrated to head."""
    manifest = target.read_manifest(snapshot_id)
    store = get_storage(settings)
    _check_restorable(settings, manifest, store)
    say(f"Restoring snapshot {manifest.id} ({len(manifest.files)} files)...")
    outcome = copy_objects(target.objects, store, [f.key for f in manifest.files], set())
    if outcome.missing or outcome.damaged:
        for key in outcome.copied:
            store.delete(key)
        problems = [
            f"{len(k)} {what} ({_shown(k)})"
            for k, what in (
                (outcome.missing, "files are missing from the backup"),
                (outcome.damaged, "files do not match their checksum"),
            )
            if k
        ]
        raise BackupError(
            f"snapshot {manifest.id} is damaged: {'; '.join(problems)}. Nothing was "
            "restored; restore an earlier snapshot (`--list` shows them)."
        )
    _restore_data_files(settings, target, manifest)
    say("Files restored and verified; restoring the database...")
    _restore_database(settings, target, manifest)
    if manifest.revision != migrate.head_revision():
        say(f"Migrating the database from {manifest.revision} to {migrate.head_revision()}...")
    migrate.upgrade(settings.database_url)
    return manifest
