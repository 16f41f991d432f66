"""A backup of 500 photos with cells and models, taken while uploads and cell saves go
on, restores to one instant of the installation; a quiet backup afterwards restores to
exactly the source (every row, every file's checksum). SQLite into a folder,
PostgreSQL into S3."""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy.engine import make_url

from app.backup import service
from app.backup.target import BackupTarget, open_target
from app.config import Settings
from tests.app.backup.conftest import (
    assert_same_installation,
    installation_files,
    installation_rows,
    s3_settings,
    seed,
)
from tests.app.conftest import Api
from tests.app.helpers import png_bytes
from tests.support.factories import COLS, ROWS
from tests.support.s3server import S3Server

PHOTOS = 500
REVIEWED = 50
# Images the writer keeps re-saving the cells of while the backup runs.
UNDER_REVIEW = 5
# Tables only ever appended to while the writer runs (no row changes afterwards).
APPEND_ONLY = ("jobs", "label_events")


@dataclass
class Writer:
    """Uploads a new photo, then re-saves one image's cells, over and over."""

    api: Api
    headers: dict[str, str]
    project_id: int
    review_ids: list[int]
    stop: threading.Event = field(default_factory=threading.Event)
    ops: int = 0
    uploads: list[str] = field(default_factory=list)
    # image id -> {version: {(row, col): label}} as each save answered
    saved: dict[int, dict[int, dict[tuple[int, int], int]]] = field(default_factory=dict)
    versions: dict[int, int] = field(default_factory=dict)
    failure: BaseException | None = None

    def upload(self) -> None:
        name = f"during-backup-{len(self.uploads):04d}.png"
        colour = (len(self.uploads) % 256, len(self.uploads) // 256, 200)
        response = self.api.client.post(
            f"/api/v1/projects/{self.project_id}/images",
            files=[("files", (name, png_bytes(64, 48, colour), "image/png"))],
            headers=self.headers,
        )
        assert response.status_code == 200, response.text
        assert response.json()["files"][0]["status"] == "stored", response.text
        self.uploads.append(name)

    def save(self) -> None:
        image_id = self.review_ids[self.ops % len(self.review_ids)]
        cells = [
            {"row": r, "col": c, "label": (self.ops + r + c) % 4}
            for r in range(ROWS)
            for c in range(COLS)
        ]
        body = {"base_version": self.versions.get(image_id, 0), "cells": cells}
        response = self.api.client.put(
            f"/api/v1/images/{image_id}/cells", json=body, headers=self.headers
        )
        assert response.status_code == 200, response.text
        state = response.json()
        self.versions[image_id] = state["version"]
        self.saved.setdefault(image_id, {})[state["version"]] = {
            (c["row"], c["col"]): c["label"] for c in state["cells"]
        }

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                self.upload()
                self.save()
                self.ops += 1
        except BaseException as exc:  # reported by the test
            self.failure = exc


def _target_for(settings: Settings, tmp_path: Path, request: pytest.FixtureRequest) -> Any:
    """SQLite backs up into a folder, PostgreSQL into S3 (both kinds stay covered)."""
    if make_url(settings.database_url).get_backend_name() == "sqlite":
        location = str(tmp_path / "backups")
        return lambda s: open_target(location, s)
    server: S3Server = request.getfixturevalue("s3_server")
    bucket = server.make_bucket(f"load-{secrets.token_hex(4)}")
    extra = s3_settings(server)
    return lambda s: open_target(f"s3://{bucket}/site", s.model_copy(update=extra))


def _check_one_instant(
    before: dict[str, list[dict[str, Any]]],
    after: dict[str, list[dict[str, Any]]],
    restored: dict[str, list[dict[str, Any]]],
    writer: Writer,
    started_ops: int,
) -> None:
    """The restored rows are the installation at one moment of the writer's run."""
    for table in APPEND_ONLY:
        assert restored[table] == after[table][: len(restored[table])]
        assert len(restored[table]) >= len(before[table])
    # Photos uploaded during the backup: a prefix of the writer's, in order.
    old_ids = {row["id"] for row in before["images"]}
    new = [row for row in restored["images"] if row["id"] not in old_ids]
    names = [row["original_filename"] for row in new]
    assert names == writer.uploads[: len(names)]
    assert started_ops <= len(names) <= len(writer.uploads)
    final_by_id = {row["id"]: row for row in after["images"]}
    assert all(row == final_by_id[row["id"]] for row in new)
    # Cells under review: exactly what one save left, at the version the image says.
    version_of = {row["id"]: row["labels_version"] for row in restored["images"]}
    under_review = set(writer.review_ids)
    for image_id in under_review:
        cells = {
            (r["row"], r["col"]): r["label"]
            for r in restored["patch_labels"]
            if r["image_id"] == image_id
        }
        version = version_of[image_id]
        assert cells == (writer.saved[image_id][version] if version else {}), image_id
    untouched = [r for r in restored["patch_labels"] if r["image_id"] not in under_review]
    assert untouched == [r for r in before["patch_labels"] if r["image_id"] not in under_review]
    before_by_id = {row["id"]: row for row in before["images"]}
    for row in restored["images"]:
        if row["id"] in old_ids and row["id"] not in under_review:
            assert row == before_by_id[row["id"]]
    for table in set(before) - {"images", "patch_labels", *APPEND_ONLY}:
        assert restored[table] == before[table] == after[table], table


@pytest.mark.slow
def test_backup_while_uploads_and_saves_run(
    api: Api,
    settings: Settings,
    tmp_path: Path,
    request: pytest.FixtureRequest,
    empty_installation: Callable[..., Settings],
) -> None:
    survey = seed(api, tmp_path, images=PHOTOS, reviewed=REVIEWED)
    location: Callable[[Settings], BackupTarget] = _target_for(settings, tmp_path, request)
    writer = Writer(
        api=api,
        headers=api.user("busy@example.org", admin=True),
        project_id=survey.project_id,
        review_ids=survey.image_ids[-UNDER_REVIEW:],
    )
    writer.save()  # every image under review has a version before the run
    for _ in writer.review_ids[1:]:
        writer.ops += 1
        writer.save()
    before = installation_rows(settings)
    thread = threading.Thread(target=writer.run, daemon=True)
    thread.start()
    while writer.ops < UNDER_REVIEW + 2 and writer.failure is None:
        time.sleep(0.01)
    started_ops = len(writer.uploads)
    try:
        during = service.take_backup(settings, location(settings))
    finally:
        ended_ops = len(writer.uploads)
        writer.stop.set()
        thread.join(timeout=60)
    assert writer.failure is None, writer.failure
    assert ended_ops > started_ops, "no upload ran while the backup did"
    after = installation_rows(settings)

    restored = empty_installation(settings.database_url)
    service.restore(restored, location(restored))
    _check_one_instant(before, after, installation_rows(restored), writer, started_ops)
    files = installation_files(restored)
    assert len(files) >= PHOTOS + 3 and all(key == sha for key, sha in files.items())
    assert during.counts["images"] >= PHOTOS + started_ops

    quiet = service.take_backup(settings, location(settings))
    assert quiet.copied_objects == len(writer.uploads) - (during.counts["images"] - PHOTOS)
    again = empty_installation(settings.database_url)
    service.restore(again, location(again))
    assert_same_installation(settings, again)
