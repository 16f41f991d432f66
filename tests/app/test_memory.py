"""Freed heap memory handed back to the system after a burst of large buffers."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import textwrap

import pytest
from PIL import Image

from app import memory
from app.config import Settings
from app.main import create_app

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


PILLOW_DEFAULT_BLOCK = 16 * 1024 * 1024

# A large image decoded and dropped: with its blocks mapped from the system, the
# memory is returned when the image is freed, with no trim.
DECODE_THEN_DROP = textwrap.dedent(
    """
    from pathlib import Path
    from PIL import Image
    from app.memory import map_images_from_the_system
    def rss_mb():
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    map_images_from_the_system()
    warm = Image.new("RGB", (64, 64))
    before = rss_mb()
    for _ in range(3):
        image = Image.new("RGB", (6000, 6000), (20, 110, 70))  # 144 MB of pixels
        held = rss_mb()
        del image
    print(held - before, rss_mb() - before)
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mmap threshold")
def test_large_images_are_returned_when_freed() -> None:
    done = subprocess.run(
        [sys.executable, "-c", DECODE_THEN_DROP], capture_output=True, text=True, check=True
    )
    held, left = (float(v) for v in done.stdout.split())
    assert held > 100  # the image was resident
    assert left < 20  # and went back with it


def test_the_service_maps_image_blocks_from_the_system(settings: Settings) -> None:
    Image.core.set_block_size(PILLOW_DEFAULT_BLOCK)  # as a fresh process starts
    try:
        create_app(settings)
        assert Image.core.get_block_size() == memory.IMAGE_BLOCK_BYTES
    finally:
        memory.map_images_from_the_system()
