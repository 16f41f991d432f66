"""CPU-heavy image work (full decodes, derivatives, crops) off the API process.

In the API process such work shares the interpreter lock with every quick request,
and a lower thread priority lowers only its share of the CPU, not of the lock: under a
burst of 144-megapixel decodes, image listings waited over 200 ms. A child process at
a lower priority holds nothing the API needs and gives the CPU up to it whenever both
want it. ``WorkPool(0, ...)`` keeps the work on low-priority threads of the calling
process instead (``SEAGRASS_WORK_PROCESSES=0``).

What runs in a work process must be an importable top-level function whose arguments
and result pickle: paths or bytes, never a Storage, a session or an open file. Its
exceptions come back as they were raised (ImageError stays ImageError). A child that
dies (killed for memory, say) fails the calls it held with WorkerLost, and the pool
starts fresh ones for the next call.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable
from concurrent.futures import Executor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool, ProcessPoolExecutor
from typing import Any, TypeVar

from app.imagebudget import DECODE_NICENESS, lower_thread_priority
from app.memory import give_back_freed_memory

T = TypeVar("T")

# Threads of the in-process fallback, as many as the derivative threads were.
FALLBACK_THREADS = 2
# What the work processes' server imports once for all of them: image decoding.
PRELOAD = ("ml.imageio", "ml.integrity")


class WorkerLost(Exception):
    """The work process running a call died before it answered (answer 503)."""

    def __init__(self) -> None:
        super().__init__(
            "the image work process stopped before it finished (out of memory?); retry"
        )


def _start_child(niceness: int) -> None:
    # Ctrl-C reaches the whole process group: the API shuts its pool down, and a
    # child interrupted mid-wait would only print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Where lowering is not allowed the work still runs, at the API's priority.
    with contextlib.suppress(OSError):
        os.nice(max(0, niceness - os.nice(0)))


def _run_in_child(fn: Callable[..., T], args: tuple[Any, ...]) -> T:
    try:
        return fn(*args)
    finally:
        # A large decode's buffers are freed by now; hand them back to the system so
        # that a burst leaves no resident memory behind.
        give_back_freed_memory()


class WorkPool:
    """A few processes (or, with ``processes`` 0, threads) at ``niceness`` that run
    image work for the API and wait for it with ``run``."""

    def __init__(self, processes: int, *, niceness: int = DECODE_NICENESS) -> None:
        self.processes = processes
        self.niceness = niceness
        self._lock = threading.Lock()
        self._executor: Executor | None = None

    def _current(self) -> Executor:
        with self._lock:
            if self._executor is None:
                self._executor = self._new_executor()
            return self._executor

    def _new_executor(self) -> Executor:
        if self.processes == 0:
            return ThreadPoolExecutor(
                FALLBACK_THREADS, thread_name_prefix="image-work", initializer=lower_thread_priority
            )
        # Children fork from a single-threaded server process that imported PRELOAD
        # once (a fork of the API itself would inherit its threads' locks mid-use).
        # Each child still re-runs the parent's main script, as spawn does: for
        # `seagrass serve` that is app.entry, which imports nothing heavy.
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(list(PRELOAD))
        return ProcessPoolExecutor(
            self.processes,
            mp_context=context,
            initializer=_start_child,
            initargs=(self.niceness,),
        )

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in a work process (blocks the calling thread; never call it on
        the event loop). Raises what ``fn`` raised, or WorkerLost."""
        executor = self._current()
        if self.processes == 0:
            return executor.submit(fn, *args).result()
        try:
            return executor.submit(_run_in_child, fn, args).result()
        except BrokenProcessPool:
            with self._lock:
                if self._executor is executor:
                    self._executor = None
            executor.shutdown(wait=False, cancel_futures=True)
            raise WorkerLost() from None

    def close(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)
