"""How to run an encoder on this machine: measured the first time, remembered in a file.

Which precision and memory layout is fastest depends on the processor and on the input
shape, and CPU flags do not tell: oneDNN picks different kernels for channels-last and
contiguous fp32 at different sizes (one layout can be twice as slow as the other on a
whole survey photo and equal on a small one), and bf16 only pays with bf16 units. So
the first time a model path meets an input shape, each candidate ``Variant`` runs the
real input once and the fastest wins. The choice is stored in a small JSON file keyed
by device model, torch version, path, shape and the candidates, so later processes on
any machine with the same processor skip the measurement, and every process on a
machine (API, workers, whatever their thread budgets) runs the same variant and so
gives the same probabilities.

bf16 is only a candidate where ``ml.device.autocast_dtype`` finds hardware for it:
emulated bf16 is so slow that measuring it once would cost more than it could save.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import torch

from ml.device import autocast_dtype, device_name
from ml.errors import SeagrassError

PLAN_FILE_VERSION = 1
PLAN_FILE_NAME = "inference-plans.json"
# A candidate faster than this is timed twice (best of two): a first call also pays for
# kernel selection and allocator growth, which matter only when the call is short.
RETIME_BELOW_S = 0.5
# A later candidate must beat the best so far by this share: near-ties (small inputs,
# a busy machine) then go to the first candidate every time instead of to the noise.
CLEAR_WIN = 0.05

_DTYPE_NAMES: dict[str, torch.dtype | None] = {
    "fp32": None,
    "bf16": torch.bfloat16,
    "fp16": torch.float16,
}

Result = TypeVar("Result")


@dataclass(frozen=True)
class Variant:
    """One way to run an encoder: a precision (None: fp32) and a memory layout."""

    dtype: torch.dtype | None
    channels_last: bool

    @property
    def precision(self) -> str:
        return next(name for name, dtype in _DTYPE_NAMES.items() if dtype == self.dtype)

    @property
    def name(self) -> str:
        layout = "channels_last" if self.channels_last else "contiguous"
        return f"{self.precision}-{layout}"

    @classmethod
    def from_name(cls, name: str) -> Variant:
        precision, _, layout = name.partition("-")
        if precision not in _DTYPE_NAMES or layout not in ("channels_last", "contiguous"):
            raise SeagrassError(f"unknown inference variant {name!r}")
        return cls(_DTYPE_NAMES[precision], layout == "channels_last")


def candidate_variants(precision: str, device: torch.device) -> list[Variant]:
    """The variants worth measuring for a requested precision ("auto", "fp32", "bf16")."""
    fp32 = [Variant(None, channels_last=False), Variant(None, channels_last=True)]
    if precision == "fp32":
        return fp32
    if precision == "bf16":
        return [Variant(torch.bfloat16, channels_last=True)]
    if precision != "auto":
        raise SeagrassError(f"unknown precision {precision!r}")
    reduced = autocast_dtype(device)
    # Reduced precision runs channels-last only: that is the layout its kernels want.
    return fp32 + ([Variant(reduced, channels_last=True)] if reduced is not None else [])


def default_plan_path() -> Path:
    """``$XDG_CACHE_HOME/seagrass/inference-plans.json`` (``~/.cache`` without it)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "seagrass" / PLAN_FILE_NAME


def plan_key(
    device: torch.device, path: str, shape: Sequence[int], candidates: Sequence[Variant]
) -> str:
    """What a measured choice depends on, as one readable string."""
    return " | ".join(
        [
            device_name(device),
            f"torch {torch.__version__}",
            path,
            "x".join(str(size) for size in shape),
            ",".join(variant.name for variant in candidates),
        ]
    )


class PlanCache:
    """Measured choices in a JSON file: ``{"version": 1, "plans": {key: record}}``.

    A record is ``{"variant": name, "seconds": {name: s}}``. A missing, unreadable or
    foreign file counts as empty; a file that cannot be written keeps the choices in
    memory only (prediction never fails for the cache's sake).
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path is not None else default_plan_path()
        self._lock = threading.Lock()
        self._plans: dict[str, dict[str, Any]] | None = None

    def lookup(self, key: str) -> Variant | None:
        with self._lock:
            record = self._load().get(key)
        if not isinstance(record, dict):
            return None
        try:
            return Variant.from_name(str(record.get("variant")))
        except SeagrassError:
            return None

    def record(self, key: str, variant: Variant, seconds: dict[str, float]) -> None:
        with self._lock:
            # Re-read first: other processes may have added plans since this one read.
            plans = self._read()
            plans[key] = {"variant": variant.name, "seconds": seconds}
            self._plans = plans
            self._write(plans)

    def _load(self) -> dict[str, dict[str, Any]]:
        if self._plans is None:
            self._plans = self._read()
        return self._plans

    def _read(self) -> dict[str, dict[str, Any]]:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        if not isinstance(data, dict) or data.get("version") != PLAN_FILE_VERSION:
            return {}
        plans = data.get("plans")
        return dict(plans) if isinstance(plans, dict) else {}

    def _write(self, plans: dict[str, dict[str, Any]]) -> None:
        payload = json.dumps({"version": PLAN_FILE_VERSION, "plans": plans}, indent=1)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            handle, temp = tempfile.mkstemp(dir=self.path.parent, prefix=".plans-", suffix=".tmp")
            with os.fdopen(handle, "w", encoding="utf-8") as out:
                out.write(payload)
            os.replace(temp, self.path)  # atomic: readers never see half a file
        except OSError:
            pass  # read-only home or full disk: the choice still holds in this process


def measure_variants(
    candidates: Sequence[Variant], run: Callable[[Variant], Result], sync: Callable[[], None]
) -> tuple[Variant, Result, dict[str, float]]:
    """Run each candidate on the real input; the fastest (see ``CLEAR_WIN``), its output
    and every timing."""
    if not candidates:
        raise SeagrassError("no inference variant to measure")
    best: tuple[Variant, Result] | None = None
    seconds: dict[str, float] = {}
    for variant in candidates:
        elapsed = float("inf")
        for _ in range(2):
            start = time.perf_counter()
            output = run(variant)
            sync()
            elapsed = min(elapsed, time.perf_counter() - start)
            if elapsed >= RETIME_BELOW_S:
                break
        seconds[variant.name] = round(elapsed, 4)
        if best is None or elapsed < (1 - CLEAR_WIN) * seconds[best[0].name]:
            best = (variant, output)
    assert best is not None
    return best[0], best[1], seconds
