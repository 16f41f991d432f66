"""One process-wide budget for decoded image memory, shared by uploads, derivatives
and synchronous predictions.

A small compressed file can declare a huge image (a 420 KB PNG of 12000 x 12000 px
decodes to over 400 MB), so decoding is admitted by what the pixels will cost, not by
what the request sent. Work that does not fit waits for memory to be freed; past a
bounded number of waiters, or after waiting too long, it is refused with BudgetBusy
(answer 503 with Retry-After) instead of the process growing until it is killed. An
image larger than the whole budget still runs, alone. When the budget empties after
large decodes, the freed heap is handed back to the system.
"""

from __future__ import annotations

import contextlib
import io
import os
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

import anyio.to_thread
from PIL import Image

from app.memory import give_back_freed_memory

MB = 1024 * 1024
# What a decode costs per pixel, beyond the file: the RGBA-or-RGB buffer Pillow
# decodes into (4 bytes covers every 8-bit mode we accept).
DECODE_BYTES_PER_PIXEL = 4
# A synchronous prediction holds the decoded photo, its RGB copy and the model's
# input; the overlay adds an RGBA composite of the full photo.
PREDICT_BYTES_PER_PIXEL = 8
OVERLAY_BYTES_PER_PIXEL = 8
# Enough of a file to find its size in any header we accept (JPEG EXIF comes first).
HEADER_BYTES = 1024 * 1024
# Hand freed memory back once at least this much was decoded since the last time.
GIVE_BACK_AFTER_BYTES = 64 * MB


# Threads that decode large images run this much nicer than the rest of the process, so
# that a burst of them leaves the CPU to the requests that are quick (Linux sets the
# priority per thread).
DECODE_NICENESS = 10
# Threads making derivatives (thumbnails, display images) at that priority.
DERIVATIVE_THREADS = 2

T = TypeVar("T")


def lower_thread_priority() -> None:
    """Lower the calling thread's CPU priority to DECODE_NICENESS (never raise it);
    a no-op where the system does not allow it."""
    try:
        tid = threading.get_native_id()
        current = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, max(current, DECODE_NICENESS))
    except (OSError, AttributeError):
        pass


_derivative_pool: ThreadPoolExecutor | None = None
_give_back: ThreadPoolExecutor | None = None
_pool_guard = threading.Lock()


def _give_back_pool() -> ThreadPoolExecutor:
    """The one thread that hands freed memory back (at normal priority: it holds the
    allocator's locks while it works)."""
    global _give_back
    with _pool_guard:
        if _give_back is None:
            _give_back = ThreadPoolExecutor(1, thread_name_prefix="give-back-memory")
    return _give_back


def run_at_low_priority(fn: Callable[..., T], *args: object) -> T:
    """Run ``fn(*args)`` on one of the low-priority derivative threads and wait for it."""
    global _derivative_pool
    with _pool_guard:
        if _derivative_pool is None:
            _derivative_pool = ThreadPoolExecutor(
                DERIVATIVE_THREADS,
                thread_name_prefix="image-derivative",
                initializer=lower_thread_priority,
            )
    return _derivative_pool.submit(fn, *args).result()


class BudgetBusy(Exception):
    """Not enough image memory free in time: retry after ``retry_after`` seconds."""

    def __init__(self, detail: str, retry_after: int) -> None:
        super().__init__(detail)
        self.detail = detail
        self.retry_after = retry_after


def declared_pixels(data: bytes | memoryview, fallback: int) -> int:
    """Width x height as the file's header declares them (no decode); ``fallback``
    when the first MiB holds no readable header (the decode will say what is wrong,
    but it must not run unaccounted)."""
    try:
        with Image.open(io.BytesIO(bytes(data[:HEADER_BYTES]))) as image:
            width, height = image.size
    except Exception:  # Pillow raises many types for bad input
        return fallback
    return int(width) * int(height)


class ImageMemoryBudget:
    """A counting budget of bytes, waited on by threads (and by the event loop
    through a worker thread)."""

    def __init__(self, limit_bytes: int, *, max_waiting: int, wait_s: float) -> None:
        self.limit = limit_bytes
        self.max_waiting = max_waiting
        self.wait_s = wait_s
        self.in_use = 0
        self.waiting = 0
        self.peak = 0
        self._since_give_back = 0
        self._cond = threading.Condition()
        # The latest hand-back of freed memory, once one was started.
        self.given_back: Future[bool] | None = None

    def _busy(self, what: str) -> BudgetBusy:
        retry = max(1, round(self.wait_s / 4))
        return BudgetBusy(
            f"the server is busy decoding other large images ({what}); retry in {retry} s",
            retry,
        )

    def acquire(self, nbytes: int) -> int:
        """Take ``nbytes`` (at most the whole budget), waiting while others hold it;
        returns what was taken, for release. Raises BudgetBusy."""
        nbytes = max(0, min(nbytes, self.limit))
        deadline = time.monotonic() + self.wait_s
        with self._cond:
            if self.in_use + nbytes <= self.limit and self.waiting == 0:
                return self._take(nbytes)
            if self.waiting >= self.max_waiting:
                raise self._busy(f"{self.waiting} requests already waiting")
            self.waiting += 1
            try:
                while self.in_use + nbytes > self.limit:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise self._busy("waited too long for memory")
                    self._cond.wait(left)
                return self._take(nbytes)
            finally:
                self.waiting -= 1

    def _take(self, nbytes: int) -> int:
        self.in_use += nbytes
        self.peak = max(self.peak, self.in_use)
        self._since_give_back += nbytes
        return nbytes

    def release(self, nbytes: int) -> None:
        with self._cond:
            self.in_use -= nbytes
            self._cond.notify_all()
            give_back = self.in_use == 0 and self._since_give_back >= GIVE_BACK_AFTER_BYTES
            if give_back:
                self._since_give_back = 0
        if give_back:
            # Trimming walks the heaps: never on the releasing thread, which may be the
            # event loop (an async hold).
            self.given_back = _give_back_pool().submit(give_back_freed_memory)

    @contextlib.contextmanager
    def hold(self, nbytes: int) -> Iterator[None]:
        """Hold ``nbytes`` of the budget while the block runs (blocking wait)."""
        taken = self.acquire(nbytes)
        try:
            yield
        finally:
            self.release(taken)

    @contextlib.asynccontextmanager
    async def hold_async(self, nbytes: int) -> AsyncIterator[None]:
        """``hold`` for the event loop: the wait happens on a worker thread."""
        taken = await anyio.to_thread.run_sync(self.acquire, nbytes)
        try:
            yield
        finally:
            self.release(taken)
