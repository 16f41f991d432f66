"""Where tensors run: CUDA when present, otherwise the CPU (with bf16 when it helps)."""

from __future__ import annotations

import platform
from functools import lru_cache

import torch


def pick_device(preferred: str | None = None) -> torch.device:
    """``preferred`` if given ("cpu", "cuda", "cuda:1"), else CUDA when available."""
    if preferred:
        return torch.device(preferred)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@lru_cache(maxsize=1)
def _cpuinfo() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="ignore") as handle:
            return handle.read()
    except OSError:
        return ""


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True when the CPU has bf16 matrix units (AMX or AVX-512 BF16).

    Without them bf16 on CPU is emulated and 10-20x slower than fp32, so nothing should
    even try it there: a single large bf16 matmul can take minutes.
    """
    flags = _cpuinfo()
    return "amx_bf16" in flags or "avx512_bf16" in flags


@lru_cache(maxsize=1)
def cpu_model() -> str:
    """The CPU's marketing name ("AMD EPYC 7B13"), or the best the platform offers."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name") and ":" in line:
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown cpu"


def device_name(device: torch.device) -> str:
    """What a timing on ``device`` depends on: the GPU's or the CPU's model name."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return cpu_model()


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """The reduced precision worth trying on ``device``, or None for plain fp32 only."""
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type == "cpu" and cpu_has_fast_bf16():
        return torch.bfloat16
    return None
