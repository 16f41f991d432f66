"""The record a bundle keeps of the run that trained it: data, settings, history."""

from __future__ import annotations

import hashlib
import math
import platform
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ml.device import autocast_dtype
from ml.training.state import TrainState


def json_safe(value: Any) -> Any:
    """A copy of ``value`` made of JSON types only (tensors and paths become plain data)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        return str(value)  # plain str: subclasses such as TorchVersion do not unpickle safely
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, torch.Tensor):
        return json_safe(value.detach().cpu().tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(v) for v in value]
    if isinstance(value, torch.device | torch.dtype):
        return str(value)
    return repr(value)


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def data_fingerprint(files: Iterable[str | Path], root: str | Path | None = None) -> str:
    """SHA-256 over sorted (relative path, size, file SHA-256) of the training files."""
    base = Path(root) if root is not None else None
    entries = []
    for raw in files:
        path = Path(raw)
        try:
            name = path.relative_to(base).as_posix() if base is not None else path.as_posix()
        except ValueError:  # a file outside the data folder (e.g. a labels CSV)
            name = f"<external>/{path.name}"
        entries.append((name, path.stat().st_size, _file_sha256(path)))
    digest = hashlib.sha256()
    for name, size, sha in sorted(entries):
        digest.update(f"{name}\0{size}\0{sha}\n".encode())
    return digest.hexdigest()


def library_versions() -> dict[str, str]:
    import torchvision

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "numpy": np.__version__,
    }


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    precision = "bf16" if autocast_dtype(device) is not None else "fp32"
    return f"cpu ({torch.get_num_threads()} threads, {precision})"


def build_provenance(
    *,
    trainer: str,
    hyperparameters: dict[str, Any],
    files: Sequence[str | Path],
    root: str | Path | None,
    state: TrainState,
    device: torch.device,
    warnings: Sequence[str] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON-safe record of a run that goes into ``bundle.meta.provenance``."""
    provenance: dict[str, Any] = {
        "trained": True,
        "trainer": trainer,
        "data": {
            "root": str(root) if root is not None else None,
            "files": len(files),
            "fingerprint": data_fingerprint(files, root),
        },
        "hyperparameters": hyperparameters,
        "epochs_run": state.epoch,
        # An interrupted run resumed from its checkpoint: where, and what ran after.
        "resumed_after_epoch": state.resumed_after,
        "epochs_this_session": state.session_epochs,
        "history": state.history,
        "wall_time_s": round(state.elapsed_s, 3),
        "device": device_description(device),
        "versions": library_versions(),
        "command": " ".join(sys.argv[:1]),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "warnings": list(warnings),
    }
    if extra:
        provenance.update(extra)
    return json_safe(provenance)
