"""``seagrass worker``: start a Celery worker process; and the embedded worker that
``seagrass serve`` runs beside the API.

The app never imports ``worker/``: both start ``celery -A worker.celery_app worker`` as
a process (exec or subprocess), so the worker code runs only in worker processes.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
from collections.abc import Sequence

from app.config import Settings, get_settings
from app.queue import QUEUES, ensure_embedded_folders, is_embedded
from ml.errors import SeagrassError

log = logging.getLogger(__name__)

POOLS = ("prefork", "solo", "threads")
PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def parse_queues(text: str) -> list[str]:
    queues = [q.strip() for q in text.split(",") if q.strip()]
    unknown = sorted(set(queues) - set(QUEUES))
    if not queues or unknown:
        raise SeagrassError(
            f"unknown queue(s) {', '.join(unknown) or '(none given)'}; "
            f"choose from {', '.join(QUEUES)}"
        )
    return list(dict.fromkeys(queues))


def worker_command(
    queues: Sequence[str],
    concurrency: int = 1,
    pool: str = "prefork",
    loglevel: str = "INFO",
    hostname: str | None = None,
) -> list[str]:
    """The argv of a worker process."""
    if concurrency < 1:
        raise SeagrassError(f"--concurrency must be at least 1, got {concurrency}")
    if pool not in POOLS:
        raise SeagrassError(f"--pool must be one of {', '.join(POOLS)}, got {pool!r}")
    argv = [
        sys.executable,
        "-m",
        "celery",
        "-A",
        "worker.celery_app",
        "worker",
        "--queues",
        ",".join(queues),
        "--concurrency",
        str(concurrency),
        "--pool",
        pool,
        "--loglevel",
        loglevel,
        # Job state lives in the database; worker-to-worker chatter only costs start-up time.
        "--without-gossip",
        "--without-mingle",
    ]
    if hostname:
        argv += ["--hostname", hostname]
    return argv


def thread_budget(settings: Settings, cores: int | None = None) -> tuple[int, int]:
    """(API threads, worker threads) when the API and one worker share this machine:
    two torch processes each using every core slow each other several-fold."""
    cores = cores or os.cpu_count() or 1
    worker = settings.worker_torch_threads or max(1, cores // 2)
    api = settings.api_torch_threads or max(1, cores - worker)
    return api, worker


def start_embedded_worker(
    settings: Settings | None = None, *, limit_api_threads: bool = True
) -> subprocess.Popen[bytes] | None:
    """Start the worker beside ``seagrass serve`` (see ``SEAGRASS_EMBEDDED_WORKER``);
    with ``limit_api_threads`` this process keeps only its share of the cores for torch."""
    settings = settings or get_settings()
    mode = settings.embedded_worker
    if mode == "never" or (mode == "auto" and not is_embedded(settings)):
        return None
    ensure_embedded_folders(settings)
    api_threads, worker_threads = thread_budget(settings)
    env = dict(os.environ)
    env["SEAGRASS_WORKER_TORCH_THREADS"] = str(worker_threads)
    if limit_api_threads:
        import torch

        torch.set_num_threads(api_threads)
    argv = worker_command(
        QUEUES, concurrency=settings.embedded_worker_concurrency, pool="prefork", loglevel="WARNING"
    )
    # Its own session, so a Ctrl-C in the terminal reaches only `serve`, which then stops
    # the worker in order; and it dies with `serve` even when that is killed outright.
    niceness = settings.embedded_worker_niceness
    process = subprocess.Popen(
        argv,
        env=env,
        start_new_session=True,
        preexec_fn=lambda: _prepare_child(niceness),
    )
    broker = (
        "embedded (files under " + str(settings.broker_dir) + ")"
        if is_embedded(settings)
        else "Redis"
    )
    print(
        f"Started a worker (pid {process.pid}, queues {','.join(QUEUES)}, broker {broker}, "
        f"{worker_threads} torch thread(s), niceness {niceness}; API {api_threads})",
        flush=True,
    )
    return process


def _prepare_child(niceness: int) -> None:
    """In the child before exec: lower its CPU priority, and ask Linux to send SIGTERM
    when the parent dies."""
    os.nice(niceness)
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def stop_embedded_worker(process: subprocess.Popen[bytes] | None, timeout_s: float = 20.0) -> None:
    """Warm shutdown (SIGTERM lets the running task finish), then kill after a timeout;
    then kill whatever is left in its process group (pool children of a killed worker)."""
    if process is None:
        return
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(process.pid, signal.SIGKILL)


def _worker(args: argparse.Namespace) -> int:
    queues = parse_queues(args.queues)
    argv = worker_command(queues, args.concurrency, args.pool, args.loglevel, args.hostname)
    settings = get_settings()
    ensure_embedded_folders(settings)
    where = "the embedded broker" if is_embedded(settings) else "Redis at SEAGRASS_BROKER_URL"
    print(f"Starting a worker on {where} for queues {','.join(queues)}", flush=True)
    sys.stdout.flush()
    os.execvp(argv[0], argv)
    return 0  # pragma: no cover - exec does not return


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "worker",
        help="run a job worker (Celery) for the given queues",
        description=(
            "Start a Celery worker process. Any number of workers may run on any number "
            "of machines against one broker (SEAGRASS_BROKER_URL) and one database."
        ),
    )
    parser.add_argument(
        "--queues", default=",".join(QUEUES), help=f"comma-separated, from {','.join(QUEUES)}"
    )
    parser.add_argument("--concurrency", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--pool", default="prefork", choices=POOLS)
    parser.add_argument("--loglevel", default="INFO")
    parser.add_argument("--hostname", default=None, help="worker name (default celery@host)")
    parser.set_defaults(func=_worker)
