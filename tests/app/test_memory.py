"""Freed heap memory handed back to the system after a burst of large buffers."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import textwrap

import pytest

from app import memory

# Many heap blocks freed together, except the last one, which pins the top of the heap
# (so glibc's own trimming of the free top cannot give any of it back).
BURST_THEN_GIVE_BACK = textwrap.dedent(
    """
    from pathlib import Path
    from app.memory import give_back_freed_memory
    def rss_mb():
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    blocks = [bytes(1000) + bytes([i % 256]) for i in range(200_000)]
    last = blocks[-1]
    del blocks
    held = rss_mb()
    assert give_back_freed_memory()
    print(held - rss_mb())
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc_trim")
def test_a_freed_burst_is_handed_back() -> None:
    done = subprocess.run(
        [sys.executable, "-c", BURST_THEN_GIVE_BACK], capture_output=True, text=True, check=True
    )
    assert float(done.stdout) > 100  # of the ~200 MB the burst held


def test_without_glibc_nothing_happens(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_library(name: str | None) -> ctypes.CDLL:
        raise OSError(f"no C library {name}")

    memory._malloc_trim.cache_clear()
    monkeypatch.setattr(memory.ctypes, "CDLL", no_library)
    try:
        assert memory.give_back_freed_memory() is False
    finally:
        memory._malloc_trim.cache_clear()


def test_the_c_library_is_looked_up_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Looking it up may run ldconfig in a subprocess: never once per call."""
    memory._malloc_trim.cache_clear()
    lookups: list[str | None] = []
    real = memory.ctypes.util.find_library

    def counted(name: str) -> str | None:
        lookups.append(name)
        return real(name)

    monkeypatch.setattr(memory.ctypes.util, "find_library", counted)
    for _ in range(3):
        memory.give_back_freed_memory()
    assert len(lookups) == 1
