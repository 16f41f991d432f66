"""Where decoded images live, and handing freed heap memory back to the system.

Pillow keeps a decoded image in blocks (16 MiB by default). Once a few such blocks were
freed, glibc serves the next ones from its heaps, and ``calloc`` then clears them while
Pillow holds the GIL: tens of milliseconds for a 144-megapixel image, more when several
decode at once, and no other request of the process runs meanwhile.
``map_images_from_the_system`` makes the blocks larger than glibc's biggest heap
allocation (32 MiB on 64-bit), so each block of a large image is mapped from the
system: it arrives cleared, and it is returned the moment the image is freed. Images
under a block's size are allocated as before.

Other large buffers freed together can still stay in the process's resident memory:
glibc returns only the free top of each heap on its own. The image memory budget calls
``give_back_freed_memory`` when it empties after large decodes, the worker after each
job. The process keeps glibc's default heap settings otherwise.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging
from collections.abc import Callable

from PIL import Image

log = logging.getLogger(__name__)

# Above glibc's largest mmap threshold (DEFAULT_MMAP_THRESHOLD_MAX, 32 MiB on 64-bit).
IMAGE_BLOCK_BYTES = 64 * 1024 * 1024


def map_images_from_the_system() -> None:
    """Allocate decoded images in blocks that glibc always maps from the system (see
    the module's docstring). Pillow's block size is per process: call it at start."""
    Image.core.set_block_size(IMAGE_BLOCK_BYTES)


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
