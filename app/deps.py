"""Per-application objects as FastAPI dependencies (set up by ``create_app``)."""

from __future__ import annotations

from fastapi import Request

from app.config import Settings
from app.storage import Storage


def get_settings_dep(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_storage_dep(request: Request) -> Storage:
    storage: Storage = request.app.state.storage
    return storage
