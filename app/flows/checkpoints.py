"""Training that survives a lost worker: each training job works in a scratch folder at a
fixed place, named after the first job of its retries, where the trainer checkpoints
after every epoch. A new attempt (the task re-delivered after its worker died, a job
queued again by the reaper, a Retry, or the Train chain restarting its step) finds the
checkpoint and goes on after its last complete epoch instead of starting over.

The folder keeps the same path across attempts because a checkpoint records the paths
of the files its run started from, and resuming refuses other settings. A finished
training removes the folder; a failed or cancelled one keeps only its checkpoint, for
a Retry, until ``prune_checkpoints`` finds it older than ``CHECKPOINT_KEEP_S``.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.config import Settings
from app.jobs.models import Job
from app.jobs.runner import JobHandle
from app.storage import scratch_root
from ml.errors import CheckpointMismatch

log = logging.getLogger(__name__)

PREFIX = "train-"
CHECKPOINT_SUFFIX = ".ckpt"
# A failed or cancelled training's checkpoint waits this long for a Retry.
CHECKPOINT_KEEP_S = 7 * 24 * 3600.0
# Retries of retries: a bound on the walk back to the first job.
MAX_LINEAGE = 1000

T = TypeVar("T")


def first_of_retries(session: Session, job: Job) -> int:
    """The id of the job that ``job`` retries, and so on back to the first one."""
    current, kind, seen = job.id, job.kind, 0
    parent = job.retry_of
    while parent is not None and seen < MAX_LINEAGE:
        row = session.execute(select(Job.kind, Job.retry_of).where(Job.id == parent)).first()
        if row is None or row[0] != kind:
            break
        current, parent, seen = parent, row[1], seen + 1
    return current


def _clear(folder: Path, keep_checkpoints: bool) -> None:
    for entry in folder.iterdir():
        if keep_checkpoints and entry.name.endswith(CHECKPOINT_SUFFIX):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


@contextlib.contextmanager
def training_dir(settings: Settings, session: Session, job: Job) -> Iterator[Path]:
    """The job's fixed scratch folder, emptied of all but its checkpoints on entry;
    removed when the block succeeds, left with only its checkpoints when it fails."""
    folder = scratch_root(settings) / f"{PREFIX}{first_of_retries(session, job)}"
    folder.mkdir(parents=True, exist_ok=True)
    _clear(folder, keep_checkpoints=True)
    try:
        yield folder
    except BaseException:
        _clear(folder, keep_checkpoints=True)
        raise
    shutil.rmtree(folder, ignore_errors=True)


def train_resuming(train: Callable[[bool], T], checkpoint: Path, handle: JobHandle) -> T:
    """``train(resume)`` with resume when an earlier attempt left ``checkpoint``; a
    checkpoint that cannot be resumed (other settings, damaged) is dropped and the
    training starts over, saying why."""
    if not checkpoint.is_file():
        return train(False)
    try:
        return train(True)
    except CheckpointMismatch as exc:
        log.warning("job %s: %s; starting over", handle.job_id, exc)
        checkpoint.unlink(missing_ok=True)
        handle.report(
            0.0,
            "starting over",
            "the earlier attempt's checkpoint could not be used, so training starts over",
            force=True,
        )
        return train(False)


def resumed_note(provenance: dict[str, Any] | None) -> tuple[int | None, str]:
    """(the epoch a trained run resumed after, or None; the job's last message)."""
    provenance = provenance or {}
    after = provenance.get("resumed_after_epoch")
    epochs = provenance.get("epochs_run")
    if not isinstance(after, int):
        return None, ""
    return after, (
        f"resumed from epoch {after} of {epochs}: an earlier attempt was interrupted, "
        "and training went on from its last saved epoch instead of starting over"
    )


def prune_checkpoints(settings: Settings, keep_s: float = CHECKPOINT_KEEP_S) -> list[Path]:
    """Remove training folders untouched for ``keep_s`` (their jobs ended long ago)."""
    root = scratch_root(settings)
    removed: list[Path] = []
    if not root.is_dir():
        return removed
    cutoff = time.time() - keep_s
    for folder in root.glob(f"{PREFIX}*"):
        try:
            newest = max([folder.stat().st_mtime] + [p.stat().st_mtime for p in folder.iterdir()])
        except OSError:
            continue
        if newest < cutoff:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed
