"""Which CPUs count as having bf16 units, and what a timing's machine is called."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from ml import device as device_module
from ml.device import autocast_dtype, cpu_has_fast_bf16, device_name, onednn_isa_cap
from ml.inference_plan import candidate_variants

CPU = torch.device("cpu")
AMX_CPUINFO = "model name\t: Intel(R) Xeon(R) Processor\nflags\t\t: fpu avx2 avx512f amx_bf16\n"


@pytest.fixture
def amx_cpu(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A CPU whose flags list AMX, with the cached answers cleared around the test."""
    for name in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(device_module, "_cpuinfo", lambda: AMX_CPUINFO)
    cpu_has_fast_bf16.cache_clear()
    device_module.cpu_model.cache_clear()
    yield
    cpu_has_fast_bf16.cache_clear()
    device_module.cpu_model.cache_clear()


def test_amx_flags_mean_bf16_units(amx_cpu: None) -> None:
    assert cpu_has_fast_bf16()
    assert autocast_dtype(CPU) == torch.bfloat16
    assert device_name(CPU) == "Intel(R) Xeon(R) Processor"


@pytest.mark.parametrize("cap", ["AVX2", "avx512_core", "AVX512_CORE_VNNI", "SSE41"])
def test_a_onednn_cap_below_bf16_makes_the_cpu_fp32_only(
    amx_cpu: None, monkeypatch: pytest.MonkeyPatch, cap: str
) -> None:
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
    assert onednn_isa_cap() == cap.upper()
    assert not cpu_has_fast_bf16()
    assert autocast_dtype(CPU) is None
    assert [v.name for v in candidate_variants("auto", CPU)] == [
        "fp32-contiguous",
        "fp32-channels_last",
    ]
    # The capped machine's plans are kept apart from the uncapped one's.
    assert device_name(CPU) == f"Intel(R) Xeon(R) Processor (oneDNN ISA capped at {cap.upper()})"


@pytest.mark.parametrize("cap", ["AVX512_CORE_AMX", "AVX512_CORE_BF16", "ALL", "default", ""])
def test_caps_that_keep_bf16_leave_the_cpu_as_it_is(
    amx_cpu: None, monkeypatch: pytest.MonkeyPatch, cap: str
) -> None:
    monkeypatch.setenv("DNNL_MAX_CPU_ISA", cap)
    assert cpu_has_fast_bf16()
