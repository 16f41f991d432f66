"""Service settings from ``SEAGRASS_*`` environment variables or a ``.env`` file."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MB = 1024 * 1024


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SEAGRASS_", env_file=".env", extra="ignore")

    database_url: str = "sqlite:///./data/seagrass.db"
    storage_dir: Path = Path("./data/files")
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
    # Failed logins per (email, client address): a burst, then a steady rate (0 = no
    # limit). Guessing passwords stays slow; a mistyped one is no trouble, and one
    # address hammering an account does not lock its owner out elsewhere.
    login_failures_burst: int = Field(default=10, ge=1)
    login_failures_per_minute: float = Field(default=5.0, ge=0)
    # Failed logins per email from all addresses together (guessing spread over many
    # addresses): a larger burst, refilled no faster than one address may guess.
    login_account_failures_burst: int = Field(default=50, ge=1)
    login_account_failures_per_minute: float = Field(default=5.0, ge=0)
    # Cookies always get the Secure flag when set; without it they get it when the
    # public URL is https or a trusted proxy says the request came over https.
    cookie_secure: bool = False
    # Addresses of reverse proxies whose X-Forwarded-For / X-Forwarded-Proto headers
    # are believed (comma-separated IPs or networks; "*" trusts everyone). Empty: the
    # headers are ignored and the client address is the socket's.
    trusted_proxies: str = ""
    # Empty = the embedded broker (see app.queue, which reads the same variable).
    broker_url: str = ""
    frontend_dir: Path | None = None
    log_level: str = "INFO"
    # Database connections per API process. Sync routes run on a thread pool of 40
    # (anyio's default) and each holds one connection, so pool + overflow = 40 keeps
    # them from waiting; with several API processes on PostgreSQL, keep the sum of
    # theirs (and the workers') under the server's max_connections. A request that
    # still waits longer than the timeout answers 503 with Retry-After.
    db_pool_size: int = Field(default=10, ge=1)
    db_max_overflow: int = Field(default=30, ge=0)
    db_pool_timeout_s: float = Field(default=10.0, gt=0)
    # Decoded image memory the whole process may use at once (uploads' checks,
    # thumbnails and display images, synchronous predictions); work past it waits, up
    # to image_memory_waiters requests for image_memory_wait_s, then gets 503.
    image_memory_mb: int = Field(default=1024, ge=16)
    image_memory_waiters: int = Field(default=16, ge=0)
    image_memory_wait_s: float = Field(default=20.0, gt=0)
    # Open job event streams (GET .../jobs/events) per user; they hold no database
    # connection, but each is a socket and a task.
    event_streams_per_user: int = Field(default=8, ge=1)
    page_limit_max: int = Field(default=500, gt=0)

    def base_url(self) -> str:
        return self.public_url.rstrip("/") or f"http://{self.host}:{self.port}"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
