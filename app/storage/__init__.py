"""File storage behind a small interface: content-addressed, atomic, with cached
thumbnails and display-size derivatives."""

from __future__ import annotations

import tempfile
from pathlib import Path

from app.config import Settings
from app.storage.base import (
    InvalidKey,
    ObjectNotFound,
    ObjectTooLarge,
    ObjectWriter,
    Storage,
    StorageError,
    StorageFull,
    StoredObject,
    is_disk_full,
    validate_key,
)
from app.storage.local import LocalStorage
from app.storage.s3 import S3Storage, parse_s3_url


def scratch_root(settings: Settings) -> Path:
    """Where jobs make their scratch folders: ``scratch_dir`` when set, else beside the
    local store (same disk) or, with an S3 store, in the system temp folder."""
    if settings.scratch_dir is not None:
        return settings.scratch_dir.resolve()
    if settings.storage_url:
        return Path(tempfile.gettempdir()) / "seagrass"
    return settings.storage_dir.resolve().parent / "tmp"


def s3_storage(bucket: str, prefix: str, settings: Settings) -> S3Storage:
    """Objects under ``prefix`` in ``bucket``, reached with the settings' S3 endpoint
    and credentials."""
    return S3Storage(
        bucket,
        prefix,
        endpoint_url=settings.s3_endpoint_url or None,
        region=settings.s3_region or None,
        access_key_id=settings.s3_access_key_id or None,
        secret_access_key=settings.s3_secret_access_key or None,
        part_size=settings.s3_part_size,
        scratch_dir=scratch_root(settings),
    )


def get_storage(settings: Settings) -> Storage:
    """The store the settings name: an S3 bucket for an ``s3://`` storage URL, else the
    local folder ``storage_dir``."""
    if settings.storage_url:
        return s3_storage(*parse_s3_url(settings.storage_url), settings)
    return LocalStorage(settings.storage_dir, fsync_directories=settings.storage_fsync_directories)


__all__ = [
    "InvalidKey",
    "LocalStorage",
    "ObjectNotFound",
    "ObjectTooLarge",
    "ObjectWriter",
    "S3Storage",
    "Storage",
    "StorageError",
    "StorageFull",
    "StoredObject",
    "get_storage",
    "is_disk_full",
    "s3_storage",
    "scratch_root",
    "validate_key",
]
