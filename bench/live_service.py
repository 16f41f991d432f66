"""A real ``seagrass serve`` in a fresh installation folder, for the benches that drive
the service through its HTTP API as the web UI does: SQLite, local files, the embedded
broker and worker that ``seagrass serve`` starts, and one user with an API token."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import httpx

from bench.serve import free_port, wait_until_serving

# Files per upload request: as the web UI's upload strip sends a folder.
UPLOAD_BATCH = 16


def seed_user(database_url: str, token_name: str = "bench") -> str:
    """Migrate the new database and create one user; return an API token for it."""
    from app import migrate
    from app.auth import service as auth_service
    from app.db import create_db_engine, make_sessionmaker
    from app.models import load_all_models

    migrate.upgrade(database_url)
    load_all_models()
    engine = create_db_engine(database_url)
    with make_sessionmaker(engine)() as session:
        user = auth_service.create_user(
            session, "bench@example.org", "bench-password", may_create_projects=True
        )
        session.flush()
        _, token = auth_service.create_api_token(session, user, token_name)
        session.commit()
    engine.dispose()
    return token


def installation_env(data_dir: Path, **settings: str) -> dict[str, str]:
    """The environment of a server whose data (database, files, broker) is ``data_dir``
    (no ``SEAGRASS_*`` variable of this shell leaks in); ``settings`` are more
    ``SEAGRASS_*`` variables (name without the prefix)."""
    inherited = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
    return {
        **inherited,
        "SEAGRASS_DATA_DIR": str(data_dir),
        "SEAGRASS_DATABASE_URL": database_url(data_dir),
        "SEAGRASS_LOG_LEVEL": "WARNING",
        **{f"SEAGRASS_{name.upper()}": value for name, value in settings.items()},
    }


def database_url(data_dir: Path) -> str:
    return f"sqlite:///{data_dir / 'seagrass.db'}"


def start_serve(env: dict[str, str], port: int, log: Path) -> subprocess.Popen[bytes]:
    """``seagrass serve`` on ``port``, once its /healthz answers (its output in ``log``)."""
    process = subprocess.Popen(
        [
            str(Path(sys.executable).with_name("seagrass")),
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ],
        env=env,
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
    )
    return wait_until_serving(process, port, log)


def stop_serve(process: subprocess.Popen[bytes]) -> None:
    process.terminate()
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def upload_photos(
    client: httpx.Client, project_url: str, photos: Sequence[tuple[str, str, bytes]]
) -> dict[str, int]:
    """Upload (key, file name, bytes) photos in batches; returns {key: image id}. Any
    photo the service does not store stops the bench, with its answer."""
    image_ids: dict[str, int] = {}
    for start in range(0, len(photos), UPLOAD_BATCH):
        batch = photos[start : start + UPLOAD_BATCH]
        files = [("files", (name, data)) for _, name, data in batch]
        outcome = client.post(f"{project_url}/images", files=files).raise_for_status()
        for (key, _, _), stored in zip(batch, outcome.json()["files"], strict=True):
            if stored["status"] != "stored":
                raise SystemExit(f"upload of {key}: {stored}")
            image_ids[key] = stored["image_id"]
    return image_ids


def tag_by_folder(client: httpx.Client, project_url: str, image_ids: dict[str, int]) -> None:
    """Tag each image with its key's folder ("Ferny/img_0001.jpg": Ferny), in one request."""
    items = [{"image_id": i, "label": key.split("/")[0]} for key, i in image_ids.items()]
    client.post(f"{project_url}/image-labels", json={"items": items}).raise_for_status()


__all__ = [
    "UPLOAD_BATCH",
    "database_url",
    "free_port",
    "installation_env",
    "seed_user",
    "start_serve",
    "stop_serve",
    "tag_by_folder",
    "upload_photos",
]
