"""Service settings from ``SEAGRASS_*`` environment variables or a ``.env`` file."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SEAGRASS_", env_file=".env", extra="ignore")

    database_url: str = "sqlite:///./data/seagrass.db"
    storage_dir: Path = Path("./data/files")
    host: str = "127.0.0.1"
    port: int = 8000


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
