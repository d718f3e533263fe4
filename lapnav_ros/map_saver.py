"""Map saving off the hot path: fusion_node's autosave hands a snapshot of the map (copied under its lock, in
memory) to this writer, which writes it on a thread of its own, so that no pose waits on disk I/O or on the
localization database being built. The newest snapshot wins (one waiting at most: a slow disk skips versions,
never queues them). A failed write (disk full, permissions) keeps the map on disk as it was (lapnav.mapdir writes
atomically), is logged once per new reason and stays in ``error`` until a later write succeeds."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from .allocator import release_free_memory
from .priority import lower_this_thread


class MapSaver:
    def __init__(self, write: Callable[[object], str], log_info, log_error, nice: int = 0):
        """``write(snapshot)`` writes one snapshot and returns a line for the log (raises on failure). ``nice``: the
        niceness the writer's thread adds to its own (Linux: per thread), so that where the CPU is short the node's
        processing threads get it first and a save takes longer instead."""
        self._write, self._info, self._err = write, log_info, log_error
        self._nice = int(nice)
        self._cv = threading.Condition()
        self._pending = None
        self._busy = False
        self._closed = False
        self.error: str | None = None  # the last write's failure (None after a success)
        self.saves = 0
        self.failures = 0
        self.last_ms = 0.0
        self._thread = threading.Thread(target=self._run, name="map-saver", daemon=True)
        self._thread.start()

    def submit(self, snapshot) -> None:
        """Queue ``snapshot`` for writing (replaces one still waiting); returns at once."""
        with self._cv:
            self._pending = snapshot
            self._cv.notify_all()

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until nothing is waiting or being written; whether it got there within ``timeout``."""
        with self._cv:
            return self._cv.wait_for(lambda: self._pending is None and not self._busy, timeout)

    def close(self, timeout: float = 120.0) -> None:
        self.flush(timeout)
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(5.0)

    def _run(self) -> None:
        lower_this_thread(self._nice)  # this thread only: saves run at the node's priority where not permitted
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._pending is not None or self._closed)
                if self._pending is None:
                    return
                snap, self._pending, self._busy = self._pending, None, True
            t0 = time.perf_counter()
            try:
                line = self._write(snap)
                self.saves += 1
                self.error = None
                self._info(line)
            except Exception as e:  # noqa: BLE001 - a failed save is reported, the node goes on
                self.failures += 1
                why = f"{type(e).__name__}: {e}" if not isinstance(e, OSError) else str(e)
                if why != self.error:
                    self._err(f"map not saved (the map on disk is kept as it was): {why}")
                self.error = why
            finally:
                self.last_ms = (time.perf_counter() - t0) * 1e3
                # a save allocates and frees a map's worth (the snapshot, the database, the staged files) on this
                # thread's arena, which glibc keeps (lapnav_ros/allocator.py): given back here, off the hot path
                del snap
                release_free_memory()
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
