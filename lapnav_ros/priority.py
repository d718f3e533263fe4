"""CPU priority of one thread (Linux: a niceness is per thread, inherited by the threads it starts afterwards)."""

from __future__ import annotations

import os

MAX_NICE = 19


def add_niceness(tid: int, n: int) -> None:
    """Add ``n`` to thread ``tid``'s niceness (0: the calling thread), capped at MAX_NICE. Raises OSError where it
    is not permitted or the thread is gone."""
    os.setpriority(os.PRIO_PROCESS, tid, min(MAX_NICE, os.getpriority(os.PRIO_PROCESS, tid) + n))
