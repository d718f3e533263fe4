"""CPU priority of one thread (Linux: a niceness is per thread, inherited by the threads it starts afterwards)."""

from __future__ import annotations

import os
import threading

MAX_NICE = 19


def add_niceness(tid: int, n: int) -> None:
    """Add ``n`` to thread ``tid``'s niceness (0: the calling thread), capped at MAX_NICE. Raises OSError where it
    is not permitted or the thread is gone."""
    os.setpriority(os.PRIO_PROCESS, tid, min(MAX_NICE, os.getpriority(os.PRIO_PROCESS, tid) + n))


def lower_this_thread(n: int) -> None:
    """Add ``n`` (> 0) to the calling thread's niceness (and so to the threads it starts afterwards); where that is
    not permitted the thread keeps the process's priority."""
    if n <= 0:
        return
    try:
        add_niceness(threading.get_native_id(), n)
    except OSError:
        pass
