"""The heap padding that keeps an upload's socket buffers from being faulted in anew."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import textwrap

import pytest

from app import memory

# Receiving an upload, as uvicorn does it: a new buffer per ~256 KiB socket read, copied
# into the request's bytearray and out again as a message, all freed a moment later.
RECEIVE_LIKE_UVICORN = textwrap.dedent(
    """
    import os, resource, sys
    from app.memory import retain_freed_memory
    if sys.argv[1] == "retain":
        assert retain_freed_memory()
    data = os.urandom(256 * 1024)
    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    before = faults()
    for _ in range(400):
        piece = data[1:] + b"x"
        body = bytearray()
        body += piece
        message = bytes(body)
        del piece, body, message
    print((faults() - before) / 100)  # page faults per MB received
    """
)


def _faults_per_mb(mode: str) -> float:
    done = subprocess.run(
        [sys.executable, "-c", RECEIVE_LIKE_UVICORN, mode],
        capture_output=True,
        text=True,
        check=True,
    )
    return float(done.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning")
def test_freed_receive_buffers_are_reused_not_faulted_in_again() -> None:
    # 256 pages make a MB: with the padding a received MB costs next to no fresh pages.
    assert _faults_per_mb("retain") < 16
    # glibc's defaults hand each freed buffer back (hundreds of faults per MB here);
    # printed, not asserted, since other C libraries and versions may differ.
    print("page faults per MB without the padding:", _faults_per_mb("default"))


def test_without_glibc_nothing_changes(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_library(name: str | None) -> ctypes.CDLL:
        raise OSError(f"no C library {name}")

    monkeypatch.setattr(memory.ctypes, "CDLL", no_library)
    assert memory.retain_freed_memory() is False
