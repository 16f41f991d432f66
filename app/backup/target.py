"""Where backups go: a local folder or an S3 prefix, laid out the same way.

``objects/``: a content-addressed store (the same stores the service uses), shared by
every snapshot, so a later backup copies only what is new. ``manifests/<id>.json``: one
per snapshot, written last and atomically, so an interrupted backup leaves no snapshot
(only objects the next one reuses).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

from botocore.exceptions import ClientError

from app.backup.schemas import Manifest
from app.config import Settings
from app.storage import LocalStorage, Storage, s3_storage
from app.storage.s3 import parse_s3_url
from ml.errors import SeagrassError

MANIFESTS = "manifests"
OBJECTS = "objects"
# Snapshot ids are UTC times (sortable) plus a random suffix.
SNAPSHOT_ID_RE = re.compile(r"[0-9]{8}T[0-9]{6}\.[0-9]{6}Z-[0-9a-f]{6}")
# A manifest lists every file of an installation; bounded so a hostile one cannot
# exhaust memory (about 200 bytes per file: some 2.5 million files).
MAX_MANIFEST_BYTES = 512 * 1024 * 1024


class BackupError(SeagrassError):
    """A backup or restore cannot go on; the message says why and what to do."""


def check_snapshot_id(snapshot_id: str) -> str:
    if SNAPSHOT_ID_RE.fullmatch(snapshot_id) is None:
        raise BackupError(
            f"{snapshot_id[:80]!r} is not a snapshot id (like 20261224T051500.123456Z-1a2b3c); "
            "`seagrass restore --from TARGET --list` shows them"
        )
    return snapshot_id


class BackupTarget(ABC):
    """A backup location: its object store and its manifests."""

    objects: Storage
    description: str

    @abstractmethod
    def _write(self, name: str, data: bytes) -> None: ...

    @abstractmethod
    def _read(self, name: str) -> bytes | None: ...

    @abstractmethod
    def _names(self) -> list[str]: ...

    def write_manifest(self, manifest: Manifest) -> None:
        self._write(check_snapshot_id(manifest.id), manifest.model_dump_json(indent=1).encode())

    def snapshot_ids(self) -> list[str]:
        """Every snapshot's id, oldest first."""
        return sorted(n for n in self._names() if SNAPSHOT_ID_RE.fullmatch(n))

    def read_manifest(self, snapshot_id: str | None = None) -> Manifest:
        """The snapshot's manifest (the newest when no id is given)."""
        if snapshot_id is None:
            ids = self.snapshot_ids()
            if not ids:
                raise BackupError(f"there is no backup in {self.description}")
            snapshot_id = ids[-1]
        data = self._read(check_snapshot_id(snapshot_id))
        if data is None:
            raise BackupError(f"there is no snapshot {snapshot_id} in {self.description}")
        try:
            return Manifest.model_validate_json(data)
        except ValueError as exc:
            raise BackupError(
                f"the manifest of snapshot {snapshot_id} is damaged or not a seagrass backup "
                f"({str(exc).splitlines()[0]})"
            ) from None


class LocalTarget(BackupTarget):
    def __init__(self, root: Path) -> None:
        self.root = root.resolve()
        self.description = str(self.root)
        self.objects = LocalStorage(self.root / OBJECTS)
        (self.root / MANIFESTS).mkdir(parents=True, exist_ok=True)

    def _path(self, name: str) -> Path:
        return self.root / MANIFESTS / f"{name}.json"

    def _write(self, name: str, data: bytes) -> None:
        target = self._path(name)
        fd, temp = tempfile.mkstemp(dir=target.parent, prefix=".manifest-")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(temp)
            raise

    def _read(self, name: str) -> bytes | None:
        path = self._path(name)
        if not path.is_file():
            return None
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise BackupError(f"the manifest {path.name} is larger than any backup makes")
        return path.read_bytes()

    def _names(self) -> list[str]:
        return [p.stem for p in (self.root / MANIFESTS).glob("*.json")]


class S3Target(BackupTarget):
    def __init__(self, url: str, settings: Settings) -> None:
        bucket, prefix = parse_s3_url(url)
        self.description = url
        self.objects = s3_storage(bucket, f"{prefix}/{OBJECTS}" if prefix else OBJECTS, settings)
        self.client: Any = self.objects.client
        self.bucket = bucket
        self.manifests = f"{prefix}/{MANIFESTS}/" if prefix else f"{MANIFESTS}/"

    def _write(self, name: str, data: bytes) -> None:
        # One PUT is atomic in S3: the manifest is there whole or not at all.
        self.client.put_object(Bucket=self.bucket, Key=f"{self.manifests}{name}.json", Body=data)

    def _read(self, name: str) -> bytes | None:
        try:
            response = self.client.get_object(
                Bucket=self.bucket, Key=f"{self.manifests}{name}.json"
            )
        except ClientError as exc:
            if str(exc.response.get("Error", {}).get("Code")) in {"404", "NoSuchKey"}:
                return None
            raise
        if int(response.get("ContentLength", 0)) > MAX_MANIFEST_BYTES:
            raise BackupError(f"the manifest {name} is larger than any backup makes")
        return bytes(response["Body"].read())

    def _names(self) -> list[str]:
        names = []
        for page in self.client.get_paginator("list_objects_v2").paginate(
            Bucket=self.bucket, Prefix=self.manifests
        ):
            for item in page.get("Contents", []):
                name = str(item["Key"])[len(self.manifests) :]
                if name.endswith(".json") and "/" not in name:
                    names.append(name[: -len(".json")])
        return names


def open_target(location: str, settings: Settings) -> BackupTarget:
    """The backup location ``location`` names: ``s3://bucket/prefix`` or a folder."""
    if not location or "\0" in location:
        raise BackupError("name a backup location: a folder or s3://bucket/prefix")
    if location.startswith("s3://"):
        try:
            return S3Target(location, settings)
        except ValueError as exc:
            raise BackupError(f"{location}: {exc}") from None
    if "://" in location:
        raise BackupError(f"{location}: a backup goes to a folder or to s3://bucket/prefix")
    return LocalTarget(Path(location).expanduser())
