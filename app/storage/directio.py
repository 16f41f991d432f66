"""Writing a whole file with O_DIRECT where the filesystem allows it.

An upload's files are kept, so buffered writes keep claiming fresh page-cache pages,
and on a virtual machine a fresh page costs far more than the copy into it (seen
here: ~300 MB/s instead of ~3 GB/s). Direct I/O sends the bytes from a small set of
reused, page-aligned buffers to the disk, as object stores do for large objects;
the fsync that follows still makes them durable. Filesystems that refuse O_DIRECT
(tmpfs, some network filesystems) and platforms without it get a plain write.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import mmap
import os
import threading
from collections.abc import Iterator

# O_DIRECT needs the buffer address, the length and the file offset aligned to the
# device's logical block size; 4096 covers 512-byte and 4K devices.
ALIGNMENT = 4096
PIECE_BYTES = 4 * 1024 * 1024
KEEP_BUFFERS = 8
O_DIRECT: int = getattr(os, "O_DIRECT", 0)


class AlignedBuffers:
    """Page-aligned buffers for direct writes, reused so that their pages stay mapped."""

    def __init__(self, size: int = PIECE_BYTES, keep: int = KEEP_BUFFERS) -> None:
        self.size = size
        self._keep = keep
        self._free: list[mmap.mmap] = []
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def take(self) -> Iterator[mmap.mmap]:
        with self._lock:
            buffer = self._free.pop() if self._free else None
        if buffer is None:
            buffer = mmap.mmap(-1, self.size)  # anonymous maps are page-aligned
        try:
            yield buffer
        finally:
            with self._lock:
                if len(self._free) < self._keep:
                    self._free.append(buffer)
                    buffer = None
            if buffer is not None:
                buffer.close()


def _pwrite_all(fd: int, data: memoryview, offset: int) -> None:
    while data:
        written = os.pwrite(fd, data, offset)
        data, offset = data[written:], offset + written


def write_file(fd: int, data: bytes, buffers: AlignedBuffers, *, direct: bool = True) -> bool:
    """Write ``data`` into the empty file ``fd`` (not fsynced). Returns whether direct
    I/O was used; False when it was not asked for, the file is smaller than a block,
    or the filesystem refuses it (then the bytes are written the ordinary way)."""
    view = memoryview(data)
    aligned_end = len(data) // ALIGNMENT * ALIGNMENT
    used_direct = (
        direct
        and O_DIRECT != 0
        and aligned_end > 0
        and _write_direct(fd, view[:aligned_end], buffers)
    )
    start = aligned_end if used_direct else 0
    _pwrite_all(fd, view[start:], start)
    return used_direct


def _write_direct(fd: int, aligned: memoryview, buffers: AlignedBuffers) -> bool:
    """Write ``aligned`` (a multiple of ALIGNMENT long) at offset 0 with O_DIRECT;
    False, with nothing written, when the filesystem refuses it."""
    flags = fcntl.fcntl(fd, fcntl.F_GETFL)
    try:
        fcntl.fcntl(fd, fcntl.F_SETFL, flags | O_DIRECT)
    except OSError:
        return False
    try:
        with buffers.take() as buffer, memoryview(buffer) as out:
            offset = 0
            while offset < len(aligned):
                length = min(buffers.size, len(aligned) - offset)
                out[:length] = aligned[offset : offset + length]
                try:
                    written = os.pwrite(fd, out[:length], offset)
                except OSError as exc:
                    if exc.errno == errno.EINVAL and offset == 0:
                        return False  # accepted the flag but not the write
                    raise
                if written < length:
                    # A short direct write leaves an unaligned offset: finish plainly.
                    fcntl.fcntl(fd, fcntl.F_SETFL, flags)
                    _pwrite_all(fd, aligned[offset + written :], offset + written)
                    return True
                offset += length
        return True
    finally:
        fcntl.fcntl(fd, fcntl.F_SETFL, flags)
