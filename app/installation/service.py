"""What this installation can run: which weights are present, which queues have a worker.

The Train pipeline, the job cards and ``GET /api/v1/capabilities`` all ask here, so the
browser can disable what cannot run, with the reason, before anyone presses it.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import torch
from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from app.config import Settings
from app.db import utcnow
from app.installation.catalog import CATALOG, WeightKind
from app.installation.models import WorkerHeartbeat
from app.installation.weights import installed
from app.queue import QUEUES
from ml.clip.loader import weights_cached
from ml.device import pick_device
from ml.errors import SeagrassError

# Rows of workers not heard from for this long are deleted when another worker writes.
FORGET_AFTER = dt.timedelta(days=1)


class WeightsMissing(SeagrassError):
    """Weights a job needs are not installed; the message says how to add them."""

    retryable = False  # running the job again cannot help until weights are added


@dataclass(frozen=True)
class WeightStatus:
    available: bool
    name: str
    path: Path | None
    reason: str | None
    how_to_add: str | None


# In a field ecologist's words: what is skipped, what still works and who can fix it
# (Train's plan says the last two once, after its summary says SeaCLIP is skipped). The
# how, commands for the server, is apart: the UI keeps it behind a disclosure.
CLIP_WHO = (
    "SeaFeats still makes patch maps from your image tags. The person who runs the server "
    "can add the CLIP weights (the file of a general image model that SeaCLIP learns from); "
    "the next Train then uses them."
)
CLIP_MISSING = f"SeaCLIP is skipped: this server has no CLIP weights. {CLIP_WHO}"
_CLIP = CATALOG[WeightKind.clip]
CLIP_HOW_TO_ADD = (
    "On the server, run `seagrass weights fetch --kind clip` (it downloads the file and "
    f"needs internet). A server without internet: download OpenAI's {_CLIP.filename} "
    f"({round((_CLIP.size or 0) / 1e6)} MB) from {_CLIP.url} on a machine with internet, "
    f"copy it onto the server and run `seagrass weights import --kind clip {_CLIP.filename}`. "
    "docs/model-weights.md has the details."
)
RESNET_MISSING = (
    "No ImageNet ResNet-18 weights are installed, so encoders start from SimCLR "
    "pretraining on your own photos or from random weights."
)
RESNET_HOW_TO_ADD = (
    "An administrator runs `seagrass weights fetch --kind resnet18`, or copies "
    f"torchvision's {CATALOG[WeightKind.resnet18].filename} onto the server and runs "
    f"`seagrass weights import --kind resnet18 {CATALOG[WeightKind.resnet18].filename}`."
)


def _configured_clip(settings: Settings) -> tuple[str, str] | None:
    """CLIP named by SEAGRASS_CLIP_MODEL / SEAGRASS_CLIP_PRETRAINED, if usable offline."""
    pretrained = settings.clip_pretrained.strip()
    if not pretrained:
        return None
    if Path(pretrained).is_file():
        return settings.clip_model, pretrained
    try:
        cached = weights_cached(settings.clip_model, pretrained)
    except SeagrassError:
        cached = False
    return (settings.clip_model, pretrained) if cached else None


def clip_for_pseudo_labels(settings: Settings) -> tuple[str, str]:
    """(open_clip model, tag or checkpoint path) for ``ml.clip.loader.load_clip``.

    Weights installed with ``seagrass weights`` come first, then the settings; with
    neither, WeightsMissing says in plain words how to add them.
    """
    entry = installed(settings.weights_dir, WeightKind.clip)
    if entry is not None:
        return entry.clip_model_arg(settings.weights_dir), str(entry.path(settings.weights_dir))
    configured = _configured_clip(settings)
    if configured is None:
        raise WeightsMissing(f"{CLIP_MISSING} {CLIP_HOW_TO_ADD}")
    return configured


def clip_weights(settings: Settings) -> WeightStatus:
    entry = installed(settings.weights_dir, WeightKind.clip)
    if entry is not None:
        return WeightStatus(True, entry.title, entry.path(settings.weights_dir), None, None)
    configured = _configured_clip(settings)
    if configured is not None:
        model, pretrained = configured
        path = Path(pretrained) if Path(pretrained).is_file() else None
        return WeightStatus(True, f"{model} ({pretrained})", path, None, None)
    return WeightStatus(False, CATALOG[WeightKind.clip].title, None, CLIP_MISSING, CLIP_HOW_TO_ADD)


def imagenet_resnet18(settings: Settings) -> WeightStatus:
    entry = installed(settings.weights_dir, WeightKind.resnet18)
    if entry is not None:
        return WeightStatus(True, entry.title, entry.path(settings.weights_dir), None, None)
    title = CATALOG[WeightKind.resnet18].title
    return WeightStatus(False, title, None, RESNET_MISSING, RESNET_HOW_TO_ADD)


def describe_device(device: torch.device | None = None) -> str:
    """The device torch work runs on here, in words ("cpu", "cuda:0 (NVIDIA H100 ...)")."""
    device = device or pick_device()
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)


def worker_id(hostname: str, pid: int) -> str:
    return f"{hostname}#{pid}"


def record_heartbeat(
    session: Session, hostname: str, pid: int, queues: list[str], device: str
) -> None:
    """Say that this worker is alive and serves ``queues``; commits."""
    now = utcnow()
    key = worker_id(hostname, pid)
    row = session.get(WorkerHeartbeat, key)
    if row is None:
        row = WorkerHeartbeat(worker_id=key, hostname=hostname, pid=pid, started_at=now)
        session.add(row)
    row.queues = sorted(queues)
    row.device = device[:255]
    row.seen_at = now
    session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.seen_at < now - FORGET_AFTER))
    session.commit()


def forget_worker(session: Session, hostname: str, pid: int) -> None:
    """A worker shutting down cleanly takes its row away at once; commits."""
    session.execute(
        delete(WorkerHeartbeat).where(WorkerHeartbeat.worker_id == worker_id(hostname, pid))
    )
    session.commit()


def live_workers(
    session: Session, settings: Settings, within_s: float | None = None
) -> list[WorkerHeartbeat]:
    """Workers heard from in the last ``within_s`` seconds (default: three heartbeats)."""
    if within_s is None:
        within_s = 3 * settings.worker_heartbeat_s
    cutoff = utcnow() - dt.timedelta(seconds=within_s)
    query = select(WorkerHeartbeat).where(WorkerHeartbeat.seen_at >= cutoff)
    return list(session.scalars(query.order_by(WorkerHeartbeat.worker_id)))


def by_queue(workers: list[WorkerHeartbeat]) -> dict[str, list[WorkerHeartbeat]]:
    """Queue name -> the workers that consume it (every known queue is a key)."""
    result: dict[str, list[WorkerHeartbeat]] = {name: [] for name in QUEUES}
    for worker in workers:
        for queue in worker.queues:
            result.setdefault(str(queue), []).append(worker)
    return result


def live_queues(
    session: Session, settings: Settings, within_s: float | None = None
) -> dict[str, list[str]]:
    """Queue name -> ids of the live workers that consume it."""
    grouped = by_queue(live_workers(session, settings, within_s))
    return {name: [w.worker_id for w in workers] for name, workers in grouped.items()}
