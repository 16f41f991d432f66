"""A real worker subprocess against real Redis (the flushed db of SEAGRASS_TEST_REDIS_URL)
and a migrated SQLite file shared with the test process, plus a tiny CLIP checkpoint."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import redis
from sqlalchemy.orm import Session, sessionmaker

from app import migrate
from app.config import Settings
from app.db import create_db_engine, make_sessionmaker
from app.queue import QueueClient, get_queue_client
from app.storage import LocalStorage
from tests.support.tiny_clip import build_tiny_clip
from tests.support.worker import WorkerProcess, worker_env


@pytest.fixture(scope="session")
def worker_redis_url(redis_url: str) -> str:
    """The db SEAGRASS_TEST_REDIS_URL names, flushed: runs given different URLs (another
    port or db number) never see each other's messages."""
    redis.Redis.from_url(redis_url).flushdb()
    return redis_url


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(model config JSON, checkpoint) of the tests' tiny open_clip."""
    tiny = build_tiny_clip(tmp_path_factory.mktemp("clip"))
    return tiny.config, tiny.checkpoint


@dataclass
class Stack:
    database_url: str
    storage_dir: Path
    broker_url: str
    broker_dir: Path
    factory: sessionmaker[Session]
    store: LocalStorage
    queue: QueueClient
    root: Path
    clip: tuple[Path, Path]

    def env(self, **extra: str) -> dict[str, str]:
        return worker_env(
            self.database_url,
            self.storage_dir,
            self.broker_url,
            self.broker_dir,
            SEAGRASS_CLIP_MODEL=str(self.clip[0]),
            SEAGRASS_CLIP_PRETRAINED=str(self.clip[1]),
            **extra,
        )

    def worker(self, name: str, **kwargs: str) -> WorkerProcess:
        pool = kwargs.pop("pool", "solo")
        return WorkerProcess(self.env(**kwargs), self.root / f"{name}.log", pool=pool)


def make_stack(root: Path, broker_url: str, clip: tuple[Path, Path]) -> Stack:
    root.mkdir(parents=True, exist_ok=True)
    database_url = f"sqlite:///{root / 'seagrass.db'}"
    migrate.upgrade(database_url)
    broker_dir = root / "broker"
    settings = Settings(broker_url=broker_url, broker_dir=broker_dir)
    return Stack(
        database_url=database_url,
        storage_dir=root / "files",
        broker_url=broker_url,
        broker_dir=broker_dir,
        factory=make_sessionmaker(create_db_engine(database_url)),
        store=LocalStorage(root / "files"),
        queue=get_queue_client(settings),
        root=root,
        clip=clip,
    )


@pytest.fixture(scope="module")
def stack(
    tmp_path_factory: pytest.TempPathFactory, worker_redis_url: str, tiny_clip: tuple[Path, Path]
) -> Stack:
    # Each module starts from an empty broker: nothing left over from a killed worker.
    redis.Redis.from_url(worker_redis_url).flushdb()
    return make_stack(tmp_path_factory.mktemp("stack"), worker_redis_url, tiny_clip)


@pytest.fixture(scope="module")
def worker(stack: Stack) -> Iterator[WorkerProcess]:
    process = stack.worker("worker").wait_ready()
    yield process
    process.discard()
