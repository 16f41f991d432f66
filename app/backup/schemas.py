"""The manifest of one backup snapshot: what it holds, and every object's checksum.

Every byte of a snapshot (the database dump, image files, model bundles, data-folder
files) is a content-addressed object in the backup's object store, named by its SHA-256;
the manifest, written last, is what makes a snapshot exist.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, Field

MANIFEST_FORMAT: Literal["seagrass-backup"] = "seagrass-backup"
MANIFEST_VERSION = 1

# Why a stored file is in the snapshot: an image's file, a model bundle, or another job
# artefact named in a job result or a model's hyperparameters (pseudo-labels, encoders,
# exports).
FileRole = Literal["image", "bundle", "artefact"]
Dialect = Literal["sqlite", "postgresql"]
# "sqlite-file": the online backup API's copy; "rows-jsonl": each table's rows as
# gzipped JSON lines read in one read-only snapshot transaction.
DumpMethod = Literal["sqlite-file", "rows-jsonl"]


class FileEntry(BaseModel):
    key: str
    size: int = Field(ge=0)
    sha256: str
    role: FileRole


class DatabaseObject(BaseModel):
    """One object of the database dump: the whole SQLite file, or one table's rows."""

    name: str  # "sqlite" or the table's name
    key: str
    size: int = Field(ge=0)
    sha256: str
    rows: int | None = None


class DatabaseDump(BaseModel):
    dialect: Dialect
    method: DumpMethod
    objects: list[DatabaseObject]
    # PostgreSQL sequences: name -> [last_value, is_called], so restored ids go on where
    # the source's did (never reusing an id a deleted row had).
    sequences: dict[str, tuple[int, bool]] = Field(default_factory=dict)


class DataFile(BaseModel):
    """A file of the data folder (secret key, installed weights), by relative path."""

    path: str
    key: str
    size: int = Field(ge=0)
    sha256: str


class Manifest(BaseModel):
    format: Literal["seagrass-backup"] = MANIFEST_FORMAT
    version: int = MANIFEST_VERSION
    id: str
    created_at: dt.datetime
    # The Alembic revision of the database in the snapshot.
    revision: str
    database: DatabaseDump
    # Rows per table at the snapshot.
    counts: dict[str, int]
    files: list[FileEntry]
    data_files: list[DataFile] = Field(default_factory=list)
    # Artefacts a job result named that were already gone from the store (an old
    # export, say); image files and bundles are never missing from a finished backup.
    missing: list[FileEntry] = Field(default_factory=list)
    # Non-secret settings at the time, for the record (not applied by a restore).
    settings: dict[str, Any] = Field(default_factory=dict)
    # Objects this backup copied, and those an earlier backup had stored already.
    copied_objects: int = 0
    reused_objects: int = 0
    seconds: float = 0.0

    def every_object(self) -> list[tuple[str, str, int]]:
        """(what, key, size) of each object the snapshot needs."""
        objects = [(f"database {o.name}", o.key, o.size) for o in self.database.objects]
        objects += [(f"{f.role} {f.key}", f.key, f.size) for f in self.files]
        objects += [(f"data file {f.path}", f.key, f.size) for f in self.data_files]
        return objects
