"""A size-limited tmpfs for disk-full tests: mount it, fill it, free it.

Mounting needs root; where it is not allowed the tests that need it are skipped with a
loud reason (and fail under CI=true, where the runner is expected to allow it).
"""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

FILLER = ".filler"


@dataclass
class SmallDisk:
    path: Path

    def fill(self, leave_bytes: int = 0) -> None:
        """Write a filler file until the disk is full, then give back ``leave_bytes``."""
        filler = self.path / FILLER
        block = b"\0" * 65536
        with filler.open("ab") as handle:
            try:
                while True:
                    handle.write(block)
                    handle.flush()
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
        if leave_bytes:
            size = filler.stat().st_size
            os.truncate(filler, max(0, size - leave_bytes))

    def free(self) -> None:
        (self.path / FILLER).unlink(missing_ok=True)

    def resize(self, size: str) -> None:
        subprocess.run(
            ["mount", "-o", f"remount,size={size}", str(self.path)], check=True, capture_output=True
        )

    def files(self) -> list[Path]:
        """Every file on the disk but the filler."""
        return sorted(p for p in self.path.rglob("*") if p.is_file() and p.name != FILLER)


def _skip(reason: str) -> None:
    message = f"!!! {reason}; the disk-full tests are NOT being run !!!"
    if os.environ.get("CI") == "true":
        pytest.fail(message)
    pytest.skip(message)


@contextlib.contextmanager
def small_disk(path: Path, size: str = "4m") -> Iterator[SmallDisk]:
    """A tmpfs of ``size`` mounted at ``path`` (made if missing) for the block."""
    if os.geteuid() != 0:
        _skip("mounting a size-limited tmpfs needs root")
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        _skip(f"could not mount a tmpfs at {path}: {mounted.stderr.strip()}")
    try:
        yield SmallDisk(path)
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False, capture_output=True)
