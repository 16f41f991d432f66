"""Keep freed heap memory in the process for reuse, or give it back (glibc only).

The service itself does not set the padding below: under bench/soak.py's mixed load it
kept a burst of large image decodes resident (server RSS 60 s after the burst 1.5x what
it was before, against 0.9x without it), and no user feels the receiving CPU it saves.
The HTTP ceiling benchmarks still use it, to measure that saving.

An upload arrives as ~256 KiB socket reads, each a new buffer that is copied on and
freed moments later. With glibc's defaults the freed top of the heap goes back to the
kernel at once (``brk``) and the next read faults it in again, page by page, zeroed:
on this project's VMs that costs several times what parsing the bytes does
(bench/heap_padding.py: receiving over loopback took ~4x the CPU per MB without the
padding below). Keeping some padding at the top of each heap stops that churn; the memory held
is bounded by the pad and what the process used at its peak anyway.

The price: large buffers freed together (a burst of big image decodes) stay in the
process's resident memory (bench/heap_after_burst.py shows RSS staying at the burst's
peak with the padding and falling back without it). So whoever frees such a burst
calls ``give_back_freed_memory`` (the image memory budget does, when it empties).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

# mallopt parameters (glibc malloc.h).
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3
# Freed memory kept at the top of a heap, and what a heap may hold unused before
# it is trimmed: a few requests' worth of socket reads and file buffers.
HEAP_PAD_BYTES = 64 * 1024 * 1024
TRIM_THRESHOLD_BYTES = 128 * 1024 * 1024
# Setting the two above stops glibc adapting this one, so set it too: blocks up to an
# upload's in-memory file size (app.images.upload.SPOOL_BYTES) come from the heap
# rather than from a fresh mapping of their own each time.
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024


def retain_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory for reuse; False where the C library is
    not glibc (nothing changes there)."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    settings = {
        M_TOP_PAD: HEAP_PAD_BYTES,
        M_TRIM_THRESHOLD: TRIM_THRESHOLD_BYTES,
        M_MMAP_THRESHOLD: MMAP_THRESHOLD_BYTES,
    }
    done = all(mallopt(option, value) == 1 for option, value in settings.items())
    if not done:
        log.warning("mallopt refused the heap padding; uploads will use more CPU")
    return done


def give_back_freed_memory() -> bool:
    """Return freed heap memory to the system now (glibc's ``malloc_trim``), from every
    arena, not only above each heap's top. Called after a burst of large image decodes,
    whose buffers would otherwise stay in the process's resident size; False where the
    C library has no malloc_trim."""
    name = ctypes.util.find_library("c")
    try:
        malloc_trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError, TypeError):
        return False
    malloc_trim.argtypes = [ctypes.c_size_t]
    malloc_trim.restype = ctypes.c_int
    malloc_trim(0)
    return True
