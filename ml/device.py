"""Where tensors run: CUDA when present, otherwise the CPU (with bf16 when it helps)."""

from __future__ import annotations

import os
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
    return ("amx_bf16" in flags or "avx512_bf16" in flags) and not _onednn_caps_bf16()


# ``ONEDNN_MAX_CPU_ISA`` values (oneDNN's ISA names) that still include bf16 units.
_BF16_ISAS = ("BF16", "AMX", "FP16", "AVX10")


def onednn_isa_cap() -> str | None:
    """The instruction set ``ONEDNN_MAX_CPU_ISA`` (or ``DNNL_MAX_CPU_ISA``) limits oneDNN
    to ("AVX2", ...), or None when it may use everything the CPU has."""
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or ""
    cap = cap.strip().upper()
    return None if cap in ("", "ALL", "DEFAULT") else cap


def _onednn_caps_bf16() -> bool:
    """True when oneDNN's ISA cap (``AVX2``, ``AVX512_CORE``...) excludes bf16 units:
    oneDNN then emulates bf16 even on a CPU whose flags list it."""
    cap = onednn_isa_cap()
    return cap is not None and not any(name in cap for name in _BF16_ISAS)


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
    cap = onednn_isa_cap()
    # A capped oneDNN runs other kernels on the same CPU: its timings are another machine's.
    return f"{cpu_model()} (oneDNN ISA capped at {cap})" if cap else cpu_model()


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """The reduced precision worth trying on ``device``, or None for plain fp32 only."""
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    if device.type == "cpu" and cpu_has_fast_bf16():
        return torch.bfloat16
    return None
