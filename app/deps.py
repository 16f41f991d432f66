"""Per-application objects as FastAPI dependencies (set up by ``create_app``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Path, Request
from pydantic import Field
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import get_session
from app.storage import Storage

# Ids are 32-bit integer columns; larger values would be a database error, not a 404.
MAX_DB_ID = 2**31 - 1
DbId = Annotated[int, Path(ge=0, le=MAX_DB_ID)]
BodyId = Annotated[int, Field(ge=0, le=MAX_DB_ID)]


# Plain lookups are ``async``: FastAPI runs a sync dependency in its thread pool, a hop
# per dependency per request that costs more than the lookup.


async def get_settings_dep(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_storage_dep(request: Request) -> Storage:
    storage: Storage = request.app.state.storage
    return storage


# Route parameters say what they need once: ``session: SessionDep``.
SessionDep = Annotated[Session, Depends(get_session)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
StorageDep = Annotated[Storage, Depends(get_storage_dep)]
