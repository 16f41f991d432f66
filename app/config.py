"""Service settings from ``SEAGRASS_*`` environment variables or a ``.env`` file."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MB = 1024 * 1024
DEFAULT_DATA_DIR = Path("./data")


def fill_from_data_dir(values: Any, defaults: dict[str, str]) -> Any:
    """Give each unset field in ``defaults`` its place under ``data_dir``.

    ``defaults`` maps a field to a name inside the data folder; ``database_url`` becomes
    a SQLite URL of that file. Runs on the raw settings (environment and arguments
    merged), so the fields keep plain types and one ``SEAGRASS_DATA_DIR`` moves a whole
    installation: database, files, broker queue, weights, secret key.
    """
    if not isinstance(values, dict):
        return values
    data_dir = Path(values.get("data_dir") or DEFAULT_DATA_DIR)
    for field, name in defaults.items():
        if values.get(field) in (None, ""):
            path = data_dir / name
            values[field] = f"sqlite:///{path}" if field == "database_url" else path
    return values


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SEAGRASS_", env_file=".env", extra="ignore")

    # Everything an installation keeps on disk lives here unless a setting below moves it.
    data_dir: Path = DEFAULT_DATA_DIR
    # Default: SQLite in <data_dir>/seagrass.db.
    database_url: str = ""
    # Default: <data_dir>/files.
    storage_dir: Path = DEFAULT_DATA_DIR / "files"
    # Sync the folder after each stored file's rename, so that it survives a power cut
    # as soon as its upload is answered; off only where losing the last few is fine.
    storage_fsync_directories: bool = True
    # Write uploaded files with O_DIRECT where the filesystem allows (see
    # app/storage/directio.py); off makes every write go through the page cache.
    storage_direct_writes: bool = True
    host: str = "127.0.0.1"
    port: int = 8000
    # Public base URL used in links the service prints (login links); empty = http://host:port.
    public_url: str = ""
    # Signs CSRF tokens. Without one set, a random key per process is used, which logs
    # everyone out on restart; set SEAGRASS_SECRET_KEY in production.
    secret_key: str = ""
    # Per-file and per-request upload limits, checked as bytes arrive.
    max_upload_bytes: int = Field(default=200 * MB, gt=0)
    max_request_bytes: int = Field(default=2048 * MB, gt=0)
    # Every other request body (JSON) is refused with 413 past this size.
    max_body_bytes: int = Field(default=16 * MB, gt=0)
    max_image_pixels: int = Field(default=150_000_000, gt=0)
    # Login sessions and one-time login links.
    session_days: int = Field(default=14, gt=0)
    login_link_minutes: int = Field(default=60 * 24, gt=0)
    # Failed logins per email and per client address: a burst, then a steady rate
    # (0 = no limit). Guessing passwords stays slow; a mistyped one is no trouble.
    login_failures_burst: int = Field(default=10, ge=1)
    login_failures_per_minute: float = Field(default=5.0, ge=0)
    # Cookies get the Secure flag when the service is reached over https.
    cookie_secure: bool = False
    # Empty = the embedded broker (see app.queue, which reads the same variable).
    broker_url: str = ""
    frontend_dir: Path | None = None
    log_level: str = "INFO"
    page_limit_max: int = Field(default=500, gt=0)
    # CLIP for pseudo-labelling when no weights are installed under <data_dir>/weights
    # (`seagrass weights`): an open_clip model name (or config JSON) and an open_clip tag
    # such as "openai" (needs the internet or its cache) or a local checkpoint file.
    clip_model: str = "ViT-B-32"
    clip_pretrained: str = "openai"
    # Where a `seagrass weights fetch` downloads from instead of the publishers' own
    # servers (a lab's mirror holding the same file names); empty = the publishers.
    weights_mirror: str = ""

    @model_validator(mode="before")
    @classmethod
    def _paths_under_data_dir(cls, values: Any) -> Any:
        return fill_from_data_dir(values, {"database_url": "seagrass.db", "storage_dir": "files"})

    @property
    def weights_dir(self) -> Path:
        """Installed model weights (CLIP, ImageNet ResNet-18): see app.installation."""
        return self.data_dir / "weights"

    @property
    def secret_key_file(self) -> Path:
        return self.data_dir / "secret_key"

    def base_url(self) -> str:
        return self.public_url.rstrip("/") or f"http://{self.host}:{self.port}"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
