"""Full against incremental backups: how long ``seagrass backup`` takes on an
installation of a few hundred photos, the first time and after a few new uploads.

Builds a fresh installation (SQLite, local files) of ``--photos`` JPEGs with their
image rows, then times: a full backup into an empty folder; a backup after
``--new`` more photos arrive (only those are copied); a backup with nothing new; and
a restore into an empty installation (every checksum verified).

    .venv/bin/python -m bench.backup                      # 300 photos of 1024x768
    .venv/bin/python -m bench.backup --photos 50          # a smoke run
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from app import migrate
from app.backup import service
from app.backup.schemas import Manifest
from app.backup.target import open_target
from app.config import Settings
from app.db import create_db_engine, make_sessionmaker
from app.images.models import Image
from app.projects.models import DEFAULT_CLASSES, DEFAULT_PROMPTS, Project
from app.storage import get_storage
from ml.device import cpu_model


def photo(seed: int, width: int, height: int) -> bytes:
    """A JPEG of smooth noise (it compresses about as much as a survey photo)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (height // 8, width // 8, 3), dtype=np.uint8)
    image = PILImage.fromarray(small).resize((width, height), PILImage.Resampling.BILINEAR)
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=90)
    return out.getvalue()


def add_photos(settings: Settings, project_id: int, seeds: range, size: tuple[int, int]) -> int:
    store = get_storage(settings)
    engine = create_db_engine(settings.database_url)
    total = 0
    try:
        with make_sessionmaker(engine)() as session:
            for seed in seeds:
                stored = store.put_bytes(photo(seed, *size))
                total += stored.size
                session.add(
                    Image(
                        project_id=project_id,
                        sha256=stored.key,
                        original_filename=f"photo-{seed:05d}.jpg",
                        width=size[0],
                        height=size[1],
                        size_bytes=stored.size,
                        mime="image/jpeg",
                    )
                )
            session.commit()
    finally:
        engine.dispose()
    return total


def new_project(settings: Settings) -> int:
    engine = create_db_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as session:
            project = Project(
                name="Bench", classes=[dict(c) for c in DEFAULT_CLASSES], prompts=DEFAULT_PROMPTS
            )
            session.add(project)
            session.commit()
            return project.id
    finally:
        engine.dispose()


def installation(root: Path) -> Settings:
    return Settings(data_dir=root, database_url=f"sqlite:///{root / 'seagrass.db'}")


def timed(label: str, work: Callable[[], Manifest], *, copies: bool = True) -> None:
    started = time.perf_counter()
    manifest = work()
    seconds = time.perf_counter() - started
    shown = f", {manifest.copied_objects} files copied" if copies else ""
    print(f"{label:34} {seconds:7.2f} s{shown}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=300)
    parser.add_argument("--new", type=int, default=10)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--height", type=int, default=768)
    args = parser.parse_args()
    size = (args.width, args.height)
    with tempfile.TemporaryDirectory(prefix="bench-backup-") as tmp:
        root = Path(tmp)
        source = installation(root / "lab")
        migrate.upgrade(source.database_url)
        project_id = new_project(source)
        total = add_photos(source, project_id, range(args.photos), size)
        print(
            f"{cpu_model()}, {dt.date.today()}: {args.photos} photos of {args.width}x"
            f"{args.height} ({total / 1e6:.1f} MB), SQLite, local files, backup to a folder"
        )
        target = open_target(str(root / "backups"), source)
        timed("full backup", lambda: service.take_backup(source, target))
        add_photos(source, project_id, range(args.photos, args.photos + args.new), size)
        timed(f"incremental, {args.new} new photos", lambda: service.take_backup(source, target))
        timed("incremental, nothing new", lambda: service.take_backup(source, target))
        restored = installation(root / "restored")
        timed(
            "restore (checksums verified)",
            lambda: service.restore(restored, target),
            copies=False,
        )


if __name__ == "__main__":
    main()
