"""The queue client the API uses to enqueue worker tasks by name.

The app never imports ``worker/``: it knows task names and queues, and sends messages
through a bare Celery client. The same ``celery_config`` is what the worker process
loads, so both sides agree on broker, serializer and routing; its settings (broker,
time limits, heartbeats) are fields of ``app.config.Settings``.

Brokers:
- ``SEAGRASS_BROKER_URL=redis://...``: production; Redis is also the result backend.
- unset: the embedded broker, kombu's filesystem transport in a folder under the data
  directory. It needs no server, so ``seagrass serve`` works alone; a worker started
  by the same command (or ``seagrass worker`` on the same machine) consumes it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
import uuid
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from queue import Empty
from typing import Any

from celery import Celery
from kombu import Exchange, Queue
from kombu.exceptions import ChannelError
from kombu.transport import TRANSPORT_ALIASES
from kombu.transport import filesystem as _filesystem
from kombu.utils.encoding import str_to_bytes
from kombu.utils.json import dumps

from app.config import Settings
from app.jobs.kinds import JOB_KINDS

log = logging.getLogger(__name__)

QUEUES = ("cpu", "train", "inference")

# Task name -> queue, as the job-kind registry routes each kind.
TASK_QUEUES: dict[str, str] = {
    **{spec.task_name: spec.queue for spec in JOB_KINDS.values()},
    # Webhook deliveries are tasks but not jobs: short HTTP requests, beside exports.
    "seagrass.deliver_webhook": "cpu",
}
if not set(TASK_QUEUES.values()) <= set(QUEUES):
    raise RuntimeError(
        f"job kinds routed to unknown queues: {set(TASK_QUEUES.values()) - set(QUEUES)}"
    )


class QueueUnavailable(Exception):
    """The broker did not answer; the API maps this to 503."""

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class _AtomicFilesystemChannel(_filesystem.Channel):
    """kombu's filesystem channel with atomic message files.

    The stock ``_put`` creates the message file under its final name and then writes
    it; a consumer can move it away in between and read an empty file, which kills the
    worker (seen under load here). Writing to a hidden temporary name and renaming
    makes a message appear whole or not at all."""

    def _put(self, queue: Any, payload: Any, **kwargs: Any) -> Any:  # type: ignore[override]
        name = f"{round(time.monotonic() * 1000)}_{uuid.uuid4()}.{queue}.msg"
        final = os.path.join(self.data_folder_out, name)
        # A leading dot keeps the partial file out of every queue's listing.
        temporary = os.path.join(self.data_folder_out, f".{name}.tmp")
        try:
            with open(temporary, "wb") as handle:
                handle.write(str_to_bytes(dumps(payload)))
            os.replace(temporary, final)
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.unlink(temporary)
            raise ChannelError(f"cannot add a message file to {self.data_folder_out}") from exc

    def _get(self, queue: Any, timeout: Any = None) -> Any:
        try:
            return super()._get(queue)
        except ValueError:
            # An unreadable file (written by an older client) was moved aside; skip it.
            log.error("dropped an unreadable message file in queue %s", queue)
            raise Empty() from None


class AtomicFilesystemTransport(_filesystem.Transport):
    Channel = _AtomicFilesystemChannel


# The embedded broker's URL scheme; registered here, so the API's client and every
# worker process (which imports this module through worker.celery_app) resolve it.
EMBEDDED_SCHEME = "seagrassfs"
TRANSPORT_ALIASES.setdefault(EMBEDDED_SCHEME, "app.queue:AtomicFilesystemTransport")


def is_embedded(settings: Settings) -> bool:
    return not settings.broker_url.strip()


def embedded_folders(settings: Settings) -> dict[str, Path]:
    root = settings.broker_dir.resolve()
    return {
        "messages": root / "messages",
        "processed": root / "processed",
        "control": root / "control",
    }


def celery_config(settings: Settings) -> dict[str, Any]:
    """Celery settings shared by the API's client and the worker processes."""
    conf: dict[str, Any] = {
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "task_default_queue": "cpu",
        # Each queue on its own direct exchange, declared the same way on both sides.
        "task_queues": [Queue(q, Exchange(q, type="direct"), routing_key=q) for q in QUEUES],
        "task_routes": {name: {"queue": q} for name, q in TASK_QUEUES.items()},
        # Survive worker loss: ack after the task ran, give the message back when the
        # worker process dies, take one message at a time.
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "task_soft_time_limit": settings.task_soft_time_limit_s,
        "task_time_limit": settings.task_time_limit_s,
        # Job state lives in the database; Celery results are only a convenience.
        "task_ignore_result": True,
        "result_expires": 24 * 3600,
        "broker_connection_timeout": settings.broker_connect_timeout_s,
        "broker_connection_retry_on_startup": True,
        "worker_hijack_root_logger": False,
        "worker_send_task_events": False,
        "task_send_sent_event": False,
    }
    if is_embedded(settings):
        folders = embedded_folders(settings)
        conf["broker_url"] = f"{EMBEDDED_SCHEME}://"
        conf["broker_transport_options"] = {
            "data_folder_in": str(folders["messages"]),
            "data_folder_out": str(folders["messages"]),
            # Processed files are moved (renamed) here, on the same file system, so two
            # consumers can never take the same message.
            "store_processed": True,
            "processed_folder": str(folders["processed"]),
            "control_folder": str(folders["control"]),
            "polling_interval": settings.broker_poll_interval_s,
        }
        conf["result_backend"] = None
    else:
        url = settings.broker_url.strip()
        conf["broker_url"] = url
        conf["result_backend"] = url
        timeout = settings.broker_connect_timeout_s
        conf["broker_transport_options"] = {
            # Longer than the longest task, or Redis would hand a running task's
            # message to a second worker.
            "visibility_timeout": settings.task_time_limit_s + 600,
            "socket_connect_timeout": timeout,
            "socket_timeout": max(timeout, 5.0),
            "max_retries": 0,
        }
        conf["redis_socket_connect_timeout"] = timeout
        conf["redis_socket_timeout"] = max(timeout, 5.0)
        conf["result_backend_transport_options"] = {"retry_policy": {"max_retries": 0}}
        conf["broker_pool_limit"] = 10
    return conf


def ensure_embedded_folders(settings: Settings) -> None:
    if is_embedded(settings):
        for folder in embedded_folders(settings).values():
            folder.mkdir(parents=True, exist_ok=True)


@dataclass
class QueueClient:
    """Sends tasks by name; never imports the task code."""

    settings: Settings
    celery: Celery

    def send(self, task_name: str, kwargs: dict[str, Any], task_id: str) -> str:
        """Enqueue ``task_name``; raise ``QueueUnavailable`` quickly when the broker is down."""
        if task_name not in TASK_QUEUES:
            raise ValueError(f"unknown task {task_name!r}")
        queue = TASK_QUEUES[task_name]
        ensure_embedded_folders(self.settings)
        started = time.monotonic()
        try:
            result = self.celery.send_task(
                task_name, kwargs=kwargs, queue=queue, task_id=task_id, retry=False
            )
        except Exception as exc:  # kombu/redis raise many types for a dead broker
            if not _is_connection_error(exc):
                raise
            waited = time.monotonic() - started
            log.warning("broker unavailable after %.2fs: %s", waited, exc)
            raise QueueUnavailable(
                "the job queue (broker) is not reachable, so the job was not started; "
                "check that Redis at SEAGRASS_BROKER_URL is running, then retry"
            ) from exc
        return str(result.id)

    def ping(self) -> bool:
        """True when the broker accepts a connection within the timeout."""
        try:
            with self.celery.connection_for_write() as conn:
                conn.ensure_connection(
                    max_retries=0, timeout=self.settings.broker_connect_timeout_s
                )
            return True
        except Exception:
            return False


def _is_connection_error(exc: BaseException) -> bool:
    from kombu.exceptions import OperationalError

    names = {type(e).__name__ for e in _chain(exc)}
    if names & {"ConnectionError", "TimeoutError", "ConnectionRefusedError"}:
        return True
    return any(isinstance(e, (OperationalError, OSError, socket.timeout)) for e in _chain(exc))


def _chain(exc: BaseException) -> list[BaseException]:
    seen: list[BaseException] = []
    current: BaseException | None = exc
    while current is not None and current not in seen:
        seen.append(current)
        current = current.__cause__ or current.__context__
    return seen


def make_celery(settings: Settings, main: str = "seagrass", results: bool = True) -> Celery:
    app = Celery(main, set_as_current=False)
    app.conf.update(celery_config(settings))
    if not results:
        # The API's client never reads Celery results (job state is in the database), and
        # a result backend that once failed to connect stays broken for the process.
        app.conf.result_backend = None
    return app


@lru_cache(maxsize=4)
def _client_for(settings: Settings) -> QueueClient:
    return QueueClient(
        settings=settings, celery=make_celery(settings, "seagrass-client", results=False)
    )


def get_queue_client(settings: Settings) -> QueueClient:
    return _client_for(settings)
