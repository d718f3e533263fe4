"""Newest-input work for a node: a worker thread that always processes the most recent complete input.

A camera does not wait. A node's subscription callbacks only match messages (cheap) and hand the complete set
to ``NewestWorker.submit``; the worker thread runs the stage on it. A set still waiting when a newer one comes
is dropped (``stale`` counts them): nothing queues stale work, so the latency of an output is at most one
service time of waiting plus its own service time, whatever the input rate. OpenCV, numba (``nogil``) and torch
release the GIL, so the executor thread keeps receiving while the worker computes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from .priority import lower_this_thread


class NewestWorker:
    def __init__(
        self,
        fn: Callable,
        name: str = "worker",
        on_stale: Callable[[], None] | None = None,
        on_done: Callable[[float, float], None] | None = None,
        workers: int = 1,
        nice: int = 0,
    ):
        """``fn(*item)`` is called on a worker thread; ``on_stale()`` when a pending item is replaced;
        ``on_done(wait_ms, run_ms)`` after each call (time waited in the slot, time of fn). ``workers`` > 1:
        that many threads, each taking the newest item when it is free (a stage whose one call cannot use the
        cores on its own: consecutive items overlap; ``fn`` must then be safe to run concurrently). ``nice``: the
        niceness its threads add to their own (Linux, per thread; lapnav_ros.priority)."""
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.fn = fn
        self.on_stale = on_stale
        self.on_done = on_done
        self.stale = 0  # items replaced by a newer one before a worker took them
        self.done = 0  # items processed
        self._cv = threading.Condition()
        self._item: tuple | None = None
        self._t_item = 0.0
        self._busy = 0  # workers running an item
        self._stop = False
        self._nice = int(nice)
        self._threads = [
            threading.Thread(target=self._run, name=name if workers == 1 else f"{name}-{i}", daemon=True)
            for i in range(workers)
        ]
        for t in self._threads:
            t.start()

    def submit(self, *item) -> bool:
        """Hand over the newest input; returns True when it replaced an older one that was still waiting."""
        with self._cv:
            replaced = self._item is not None
            self._item, self._t_item = item, time.perf_counter()
            if replaced:
                self.stale += 1
            self._cv.notify()
        if replaced and self.on_stale is not None:
            self.on_stale()
        return replaced

    def pending(self) -> bool:
        """A newer input is waiting (the running one has been overtaken)."""
        with self._cv:
            return self._item is not None

    def idle(self) -> bool:
        """Nothing waiting and nothing running."""
        with self._cv:
            return self._item is None and not self._busy

    def wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.idle():
                return True
            time.sleep(0.005)
        return self.idle()

    def stop(self, timeout: float = 10.0) -> None:
        """Finish the running item (a pending one is dropped) and end the thread."""
        with self._cv:
            self._stop = True
            self._item = None
            self._cv.notify()
        end = time.monotonic() + timeout
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(max(0.0, end - time.monotonic()))

    def _run(self) -> None:
        lower_this_thread(self._nice)
        while True:
            with self._cv:
                while self._item is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                item, t_item = self._item, self._t_item
                self._item = None
                self._busy += 1
            t0 = time.perf_counter()
            try:
                self.fn(*item)  # fn is expected to catch its own errors (LapnavNode.guarded)
            finally:
                t1 = time.perf_counter()
                with self._cv:
                    self._busy -= 1
                    self.done += 1
                if self.on_done is not None:
                    self.on_done((t0 - t_item) * 1e3, (t1 - t0) * 1e3)
