"""File storage behind a small interface: content-addressed, atomic, with cached
thumbnails and display-size derivatives."""

from __future__ import annotations

from app.config import Settings
from app.storage.base import (
    InvalidKey,
    ObjectNotFound,
    ObjectTooLarge,
    ObjectWriter,
    Storage,
    StorageError,
    StoredObject,
    validate_key,
)
from app.storage.local import LocalStorage


def get_storage(settings: Settings) -> Storage:
    """The store the settings name (the local folder ``storage_dir`` for now)."""
    return LocalStorage(
        settings.storage_dir,
        fsync_directories=settings.storage_fsync_directories,
        direct_writes=settings.storage_direct_writes,
    )


__all__ = [
    "InvalidKey",
    "LocalStorage",
    "ObjectNotFound",
    "ObjectTooLarge",
    "ObjectWriter",
    "Storage",
    "StorageError",
    "StoredObject",
    "get_storage",
    "validate_key",
]
