"""The FastAPI application factory."""

from __future__ import annotations

import logging
import secrets
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.api import api_router
from app.apidocs import install_api_docs
from app.auth.service import LoginThrottle
from app.config import Settings, get_settings
from app.db import engine_from_settings, make_sessionmaker
from app.errors import (
    configure_logging,
    document_problems,
    install_error_handlers,
    install_outermost,
)
from app.headers import install_http_middleware
from app.imagebudget import MB, ImageMemoryBudget
from app.jobs.events import JobEventHub
from app.jobs.reaper import install_reaper
from app.memory import map_images_from_the_system
from app.opencounts import open_counts
from app.ratelimit import RateLimiter
from app.storage import get_storage

log = logging.getLogger(__name__)
DEFAULT_FRONTEND_DIR = Path(__file__).resolve().parents[1] / "frontend"


def _stored_secret_key(settings: Settings) -> str:
    """A key kept beside the data (created once), so every process and restart agrees."""
    path = settings.secret_key_file
    try:
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            temp = path.with_name(f".secret_key.{secrets.token_hex(4)}")
            temp.write_text(secrets.token_hex(32))
            temp.chmod(0o600)
            temp.replace(path) if not path.exists() else temp.unlink()
        key = path.read_text().strip()
        if key:
            return key
    except OSError as exc:
        log.warning("cannot keep a secret key at %s (%s); using one for this process", path, exc)
    return secrets.token_hex(32)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    if not settings.secret_key:
        settings = settings.model_copy(update={"secret_key": _stored_secret_key(settings)})
    configure_logging(settings.log_level)
    map_images_from_the_system()
    app = FastAPI(
        title="Seagrass survey service",
        version="0.1.0",
        description="Upload survey images, tag them, review patch maps, train and export.",
        openapi_url="/api/v1/openapi.json",
        docs_url=None,
        redoc_url=None,
        # JSON bodies are read into memory; the upload route sets its own (streamed) limit.
        max_body_size=settings.max_body_bytes,
    )
    engine = engine_from_settings(settings)
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessionmaker = make_sessionmaker(engine)
    app.state.storage = get_storage(settings)
    # Files a crashed writer left half-written (only ones old enough not to be live).
    swept = app.state.storage.clean_temp()
    if swept:
        log.info("removed %d stale temporary files from storage", swept)
    app.state.login_throttle = LoginThrottle(
        pair=RateLimiter(
            settings.login_failures_per_minute,
            settings.login_failures_burst,
            what="failed logins from this address",
        ),
        account=RateLimiter(
            settings.login_account_failures_per_minute,
            settings.login_account_failures_burst,
            what="failed logins to this account",
        ),
        # One failure per quiet window: see LoginThrottle.
        recent=RateLimiter(
            1 / settings.login_quiet_minutes, 1, what="failed logins from this address lately"
        ),
    )
    app.state.image_budget = ImageMemoryBudget(
        settings.image_memory_mb * MB,
        max_waiting=settings.image_memory_waiters,
        wait_s=settings.image_memory_wait_s,
    )
    app.state.job_events = JobEventHub(
        app.state.sessionmaker,
        per_user_limit=settings.event_streams_per_user,
        counts=open_counts(settings, "event-streams"),
    )
    install_error_handlers(app)
    document_problems(app)
    install_outermost(app)
    install_http_middleware(app, settings)  # outside everything, the request-id layer too

    @app.get("/healthz", tags=["health"])
    def healthz() -> dict[str, str]:
        return {"status": "ok"}

    app.include_router(api_router())
    install_api_docs(app, app.openapi_url or "")
    install_reaper(app)  # fails jobs whose worker stopped sending heartbeats

    frontend = settings.frontend_dir or DEFAULT_FRONTEND_DIR
    if (frontend / "index.html").is_file():
        app.mount("/", StaticFiles(directory=frontend, html=True), name="frontend")
    return app
