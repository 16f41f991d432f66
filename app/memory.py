"""Hand freed heap memory back to the system (glibc only).

Large buffers freed together (a burst of big image decodes) can stay in the process's
resident memory: glibc returns only the free top of each heap on its own. The image
memory budget calls ``give_back_freed_memory`` when it empties after large decodes.
The process keeps glibc's default heap settings otherwise.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging
from collections.abc import Callable

log = logging.getLogger(__name__)


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, looked up once (the lookup may run ``ldconfig``)."""
    try:
        trim = ctypes.CDLL(ctypes.util.find_library("c")).malloc_trim
    except (OSError, AttributeError, TypeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


def give_back_freed_memory() -> bool:
    """Return freed heap memory to the system now (``malloc_trim``), from every arena,
    not only above each heap's top; False where the C library has no malloc_trim. It
    walks the heaps, so call it off the event loop."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
