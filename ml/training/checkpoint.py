"""Checkpoints and the epoch loop every trainer runs.

:func:`run_epochs` checkpoints atomically after every epoch and, on ``resume``,
continues an interrupted run from its last complete epoch to the same epoch count.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ml.bundle import atomic_torch_save
from ml.errors import CheckpointMismatch, TrainingError
from ml.training.progress import Reporter
from ml.training.provenance import json_safe
from ml.training.state import TrainState

CHECKPOINT_FORMAT = "seagrass-train-checkpoint"
CHECKPOINT_VERSION = 1


def rng_state() -> dict[str, Any]:
    """The random state of python, numpy and torch, storable with weights_only."""
    version, mt, gauss = random.getstate()
    np_state: Any = np.random.get_state()
    state: dict[str, Any] = {
        "python": [version, list(mt), gauss],
        "numpy": [
            str(np_state[0]),
            torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    version, mt, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in mt), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state(
        (str(name), keys.numpy().astype(np.uint32), int(pos), int(has_gauss), float(cached))
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def checkpoint_path_for(out: str | Path) -> Path:
    """Where the training checkpoint of a run writing ``out`` lives (beside it)."""
    out = Path(out)
    return out.with_name(out.name + ".ckpt")


def save_checkpoint(path: str | Path, state: TrainState) -> None:
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "epoch": state.epoch,
        "model": {k: v.detach().cpu() for k, v in state.model.state_dict().items()},
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict() if state.scheduler is not None else None,
        "history": json_safe(state.history),
        "config": json_safe(state.config),
        "extra": state.extra,
        "elapsed_s": state.elapsed_s,
        "rng": rng_state(),
    }
    atomic_torch_save(payload, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a training checkpoint (weights_only: never executes code from the file)."""
    path = Path(path)
    if not path.is_file():
        raise TrainingError(f"no training checkpoint to resume at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointMismatch(f"{path} is not a readable training checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointMismatch(f"{path} is not a seagrass training checkpoint")
    return payload


# Settings that may differ between an interrupted run and its resumption.
RESUMABLE_DIFFERENCES = frozenset({"device", "resume", "out", "num_threads"})


def restore_checkpoint(path: str | Path, state: TrainState) -> None:
    """Load a checkpoint into ``state``; refuse one written with other settings."""
    payload = load_checkpoint(path)
    saved = payload.get("config") or {}
    current = json_safe(state.config)
    changed = sorted(
        key
        for key in set(saved) | set(current)
        if key not in RESUMABLE_DIFFERENCES and saved.get(key) != current.get(key)
    )
    if changed:
        raise CheckpointMismatch(
            f"cannot resume from {path}: it was written with other settings "
            f"({', '.join(changed)}); rerun with the same settings or with resume=False"
        )
    try:
        state.model.load_state_dict(payload["model"])
        state.optimizer.load_state_dict(payload["optimizer"])
        if state.scheduler is not None and payload.get("scheduler") is not None:
            state.scheduler.load_state_dict(payload["scheduler"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise CheckpointMismatch(f"checkpoint {path} does not fit this model: {exc}") from exc
    state.epoch = int(payload["epoch"])
    state.history = list(payload.get("history") or [])
    state.extra = dict(payload.get("extra") or {})
    state.elapsed_s = float(payload.get("elapsed_s") or 0.0)
    set_rng_state(payload["rng"])


EpochFn = Callable[[int], dict[str, Any]]


def run_epochs(
    state: TrainState,
    *,
    epochs: int,
    run_epoch: EpochFn,
    checkpoint: str | Path | None,
    resume: bool = False,
    reporter: Reporter | None = None,
) -> TrainState:
    """Run epochs ``state.epoch .. epochs-1``, checkpointing after each one.

    ``run_epoch(epoch)`` trains one epoch and returns its record (``loss`` and any
    validation metrics, JSON-safe); it is appended to ``state.history``. With
    ``resume`` and an existing checkpoint, training continues where it stopped.
    """
    if epochs < 1:
        raise TrainingError(f"epochs must be at least 1, got {epochs}")
    if resume:
        if checkpoint is None:
            raise TrainingError("resume needs a checkpoint path")
        if Path(checkpoint).is_file():
            restore_checkpoint(checkpoint, state)
            state.resumed_after = state.epoch
            if reporter is not None:
                reporter(
                    epoch=state.epoch,
                    epochs=epochs,
                    step=0,
                    steps=1,
                    message=f"resumed after epoch {state.epoch} of {epochs} from its checkpoint",
                )
        else:
            raise TrainingError(f"resume=True but there is no checkpoint at {checkpoint}")
    if state.epoch > epochs:
        raise CheckpointMismatch(
            f"the checkpoint has already run {state.epoch} epochs, more than epochs={epochs}"
        )
    while state.epoch < epochs:
        started = time.perf_counter()
        record = dict(run_epoch(state.epoch))
        record.setdefault("epoch", state.epoch + 1)
        record["wall_s"] = round(time.perf_counter() - started, 3)
        state.elapsed_s += record["wall_s"]
        state.history.append(json_safe(record))
        state.epoch += 1
        state.session_epochs += 1
        if checkpoint is not None:
            save_checkpoint(checkpoint, state)
        if reporter is not None:
            loss = record.get("loss")
            reporter(
                epoch=state.epoch - 1,
                epochs=epochs,
                step=1,
                steps=1,
                loss=float(loss) if isinstance(loss, int | float) else None,
                message=f"epoch {state.epoch}/{epochs} done",
                metrics={k: v for k, v in record.items() if k != "loss"},
            )
    return state
