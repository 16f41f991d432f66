"""Writing a whole file from a reused, page-aligned buffer, with O_DIRECT where the
filesystem allows it.

An upload's files are kept, so buffered writes keep claiming fresh page-cache pages,
and on a virtual machine a fresh page costs far more than the copy into it (seen
here: ~300 MB/s instead of ~3 GB/s). Direct I/O sends the bytes from a small pool of
reused buffers straight to the disk, as object stores do for large objects; the
fsync that follows still makes them durable. The same buffer holds the whole object
while it is hashed and checked, so assembling it costs one copy into memory that is
already mapped. Filesystems that refuse O_DIRECT (tmpfs, some network filesystems)
and platforms without it get a plain write of the same bytes.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import mmap
import os
import threading
from collections.abc import Iterator, Sequence

# O_DIRECT needs the buffer address, the length and the file offset aligned to the
# device's logical block size; 4096 covers 512-byte and 4K devices.
ALIGNMENT = 4096
# Buffers come in multiples of this; the pool keeps at most KEEP_BYTES of them.
BUFFER_STEP = 4 * 1024 * 1024
KEEP_BYTES = 64 * 1024 * 1024
O_DIRECT: int = getattr(os, "O_DIRECT", 0)


class AlignedBuffers:
    """Page-aligned buffers, reused so that their pages stay mapped."""

    def __init__(self, keep_bytes: int = KEEP_BYTES) -> None:
        self._keep_bytes = keep_bytes
        self._free: list[mmap.mmap] = []
        self._lock = threading.Lock()

    @contextlib.contextmanager
    def take(self, size: int) -> Iterator[mmap.mmap]:
        """A buffer of at least ``size`` bytes (its contents are whatever was there)."""
        with self._lock:
            fitting = [b for b in self._free if len(b) >= size]
            buffer = min(fitting, key=len) if fitting else None
            if buffer is not None:
                self._free.remove(buffer)
        if buffer is None:
            capacity = max(BUFFER_STEP, -(-size // BUFFER_STEP) * BUFFER_STEP)
            buffer = mmap.mmap(-1, capacity)  # anonymous maps are page-aligned
        try:
            yield buffer
        finally:
            with self._lock:
                if sum(map(len, self._free)) + len(buffer) <= self._keep_bytes:
                    self._free.append(buffer)
                    buffer = None
            if buffer is not None:
                with contextlib.suppress(BufferError):  # a view still held: GC frees it
                    buffer.close()

    def free_bytes(self) -> int:
        with self._lock:
            return sum(map(len, self._free))


def fill(buffer: mmap.mmap, pieces: Sequence[bytes | memoryview]) -> int:
    """Copy ``pieces`` one after another to the start of ``buffer``; returns the size."""
    offset = 0
    out = memoryview(buffer)
    for piece in pieces:
        out[offset : offset + len(piece)] = piece
        offset += len(piece)
    return offset


def _pwrite(fd: int, data: memoryview, offset: int) -> int:
    written = os.pwrite(fd, data, offset)
    if written <= 0:
        raise OSError(errno.EIO, "write made no progress")
    return written


def _pwrite_all(fd: int, data: memoryview, offset: int) -> None:
    while data:
        written = _pwrite(fd, data, offset)
        data, offset = data[written:], offset + written


def write_file(fd: int, buffer: mmap.mmap, size: int, *, direct: bool = True) -> bool:
    """Write the first ``size`` bytes of ``buffer`` into the empty file ``fd`` (not
    fsynced). Returns whether direct I/O was used; False when it was not asked for,
    the file is smaller than a block, or the filesystem refuses it (then the bytes
    are written the ordinary way)."""
    aligned_end = size // ALIGNMENT * ALIGNMENT
    view = memoryview(buffer)[:size]
    used_direct = (
        direct and O_DIRECT != 0 and aligned_end > 0 and _write_direct(fd, view[:aligned_end])
    )
    start = aligned_end if used_direct else 0
    _pwrite_all(fd, view[start:], start)
    return used_direct


def _write_direct(fd: int, aligned: memoryview) -> bool:
    """Write ``aligned`` (page-aligned, a multiple of ALIGNMENT long) at offset 0 with
    O_DIRECT; False, with nothing written, when the filesystem refuses it."""
    flags = fcntl.fcntl(fd, fcntl.F_GETFL)
    try:
        fcntl.fcntl(fd, fcntl.F_SETFL, flags | O_DIRECT)
    except OSError:
        return False
    try:
        offset = 0
        while offset < len(aligned):
            try:
                written = _pwrite(fd, aligned[offset:], offset)
            except OSError as exc:
                if exc.errno == errno.EINVAL and offset == 0:
                    return False  # accepted the flag but not the write
                raise
            offset += written
            if offset % ALIGNMENT:
                # A short direct write left an unaligned offset: finish plainly.
                fcntl.fcntl(fd, fcntl.F_SETFL, flags)
                _pwrite_all(fd, aligned[offset:], offset)
                return True
        return True
    finally:
        fcntl.fcntl(fd, fcntl.F_SETFL, flags)
