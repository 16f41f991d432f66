"""Response body of an import."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from app.images.schemas import MetadataReport


class ImportedFileRead(BaseModel):
    path: str
    status: Literal["stored", "duplicate", "rejected"]
    image_id: int | None = None
    label: str | None = None
    reason: str | None = None


class ImportResult(BaseModel):
    stored: int
    duplicate: int
    rejected: int
    labelled: int
    files: list[ImportedFileRead]
    metadata: MetadataReport | None = None
