"""The worker's Celery application, configured exactly like the API's queue client.

Each worker process gets its own database engine (created after the fork), its own
torch thread budget (``SEAGRASS_WORKER_TORCH_THREADS``), and on start-up runs the
reaper once, so jobs left ``running`` by a killed worker are failed with a reason.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from functools import lru_cache
from typing import Any

from celery import signals
from sqlalchemy.orm import Session, sessionmaker

from app.config import get_settings
from app.flows.checkpoints import prune_checkpoints
from app.installation.service import describe_device, forget_worker, record_heartbeat
from app.memory import give_back_freed_memory, map_images_from_the_system
from app.models import load_all_models
from app.queue import ensure_embedded_folders, get_queue_client, make_celery

log = logging.getLogger("worker")

# Every table on the metadata, so foreign keys between domains resolve.
load_all_models()
map_images_from_the_system()
settings = get_settings()
ensure_embedded_folders(settings)
app = make_celery(settings, "seagrass")
app.conf.include = ["worker.tasks.jobs", "worker.tasks.webhooks"]
# Processed message files of the embedded broker older than this are removed at start.
PROCESSED_KEEP_S = 3600.0


@lru_cache(maxsize=1)
def _factory_for_pid(pid: int) -> sessionmaker[Session]:
    from app.db import engine_from_settings, make_sessionmaker

    del pid  # the cache key: a forked child must not reuse its parent's engine
    return make_sessionmaker(engine_from_settings(settings))


def session_factory() -> sessionmaker[Session]:
    return _factory_for_pid(os.getpid())


def set_torch_threads() -> None:
    threads = settings.worker_torch_threads
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
        with contextlib.suppress(RuntimeError):  # already set in this process
            torch.set_num_interop_threads(max(1, threads))


@signals.worker_process_init.connect
def _on_process_init(**_: Any) -> None:
    set_torch_threads()


@signals.task_postrun.connect
def _give_back_memory(**_: Any) -> None:
    # A job that predicted on a 144-megapixel photo leaves gigabytes of freed buffers
    # in the child's heap (the soak saw a child at 2.6 GB); the child lives on to run
    # more jobs, so hand them back to the system between jobs.
    give_back_freed_memory()


# Imported once in the parent, so prefork children (including one replacing a killed
# child) start with torch and the job code already loaded.
PRELOAD = (
    "torch",
    "app.modelversions.service",
    "app.predictions.service",
    "ml.predictor",
    "ml.training.seafeats",
    "ml.training.seaclip",
    "ml.training.simclr",
)


@signals.worker_init.connect
def _on_worker_init(**_: Any) -> None:
    import importlib

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:  # a missing optional part fails its own jobs, not the worker
            log.exception("could not preload %s", name)
    # The solo pool runs tasks in this process; prefork children get the signal above.
    set_torch_threads()


class Heartbeat:
    """Records, every ``SEAGRASS_WORKER_HEARTBEAT_S``, that this worker serves its queues
    (``GET /api/v1/capabilities`` reads it), and removes the record at shutdown."""

    def __init__(self, hostname: str, queues: list[str]) -> None:
        self.hostname, self.queues = hostname, queues
        self.pid = os.getpid()
        self.stop = threading.Event()
        self._device = ""
        self.thread = threading.Thread(target=self._run, name="worker-heartbeat", daemon=True)

    def _beat(self) -> None:
        with session_factory()() as session:
            record_heartbeat(session, self.hostname, self.pid, self.queues, self._device)

    def _run(self) -> None:
        self._device = describe_device()
        while True:
            try:
                self._beat()
            except Exception:  # the database may be briefly away; try again next beat
                log.warning("could not record the worker heartbeat", exc_info=True)
            if self.stop.wait(settings.worker_heartbeat_s):
                return

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        with contextlib.suppress(Exception), session_factory()() as session:
            forget_worker(session, self.hostname, self.pid)


_heartbeat: list[Heartbeat] = []


def _consumed_queues(consumer: Any) -> list[str]:
    try:
        return sorted(q.name for q in consumer.task_consumer.queues)
    except AttributeError:
        return sorted(app.amqp.queues.consume_from or app.amqp.queues)


@signals.worker_ready.connect
def _on_worker_ready(sender: Any = None, **_: Any) -> None:
    from app.jobs.reaper import reap_stale_jobs

    heartbeat = Heartbeat(getattr(sender, "hostname", "worker"), _consumed_queues(sender))
    heartbeat.thread.start()
    _heartbeat.append(heartbeat)

    try:
        with session_factory()() as session:
            reaped = reap_stale_jobs(
                session,
                settings.job_stale_after_s,
                queue=get_queue_client(settings),
                max_attempts=settings.job_max_attempts,
            )
        if reaped:
            log.warning("reaped stale jobs at start-up: %s", reaped)
    except Exception:
        log.exception("start-up reaper failed")
    try:
        pruned = prune_checkpoints(settings)
        if pruned:
            log.info("removed %s old training checkpoints", len(pruned))
    except Exception:
        log.exception("could not prune old training checkpoints")
    _prune_processed()


@signals.worker_shutdown.connect
def _on_worker_shutdown(**_: Any) -> None:
    while _heartbeat:
        _heartbeat.pop().close()


def _prune_processed() -> None:
    from app.queue import embedded_folders, is_embedded

    if not is_embedded(settings):
        return
    folder = embedded_folders(settings)["processed"]
    cutoff = time.time() - PROCESSED_KEEP_S
    for entry in folder.glob("*.msg"):
        try:
            if entry.stat().st_mtime < cutoff:
                entry.unlink()
        except OSError:
            pass
