"""Functions the work pool tests send to a child process: a module of their own that
imports next to nothing, since the child imports it to unpickle them."""

from __future__ import annotations

import os
import signal
import sys
import threading


def where_and_how_nice() -> tuple[int, int]:
    return os.getpid(), os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def has_torch() -> bool:
    return "torch" in sys.modules
