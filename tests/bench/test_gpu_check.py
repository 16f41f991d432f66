"""The GPU check script runs: its CPU smoke mode exercises every stage at toy sizes."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "bench" / "gpu_check.sh"


def run_check(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHON": sys.executable, "GPU_CHECK_LIMIT_S": "240"}
    return subprocess.run(
        ["bash", str(SCRIPT), *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


@pytest.mark.slow
def test_cpu_smoke_prints_every_figure() -> None:
    result = run_check("--cpu-smoke")
    assert result.returncode == 0, result.stdout + result.stderr
    out = result.stdout
    assert "SeaFeats training, whole 512x320 images" in out
    assert "SeaCLIP training, 64 px cells" in out
    assert "JPEG decode 512x320" in out
    # (a) names the variant it chose: fp32 here, bf16 where the CPU has bf16 units
    chosen = r"\(a\) Predictor, two models.* ran (fp32|bf16)-(contiguous|channels_last)"
    assert re.search(chosen, out), out
    # stage (b) measures every variant the Predictor would choose from on this device
    assert out.count("(b) two networks") >= 2
    assert "gpu_check done" in out


def test_without_a_gpu_it_says_so_and_fails() -> None:
    smi = shutil.which("nvidia-smi")
    if smi and subprocess.run([smi, "-L"], capture_output=True, check=False).returncode == 0:
        pytest.skip("a GPU is present here")
    result = run_check()
    assert result.returncode == 2
    assert "no NVIDIA GPU here" in result.stderr
