"""Exact / approximate time synchronisation of N message streams (message_filters is not available here).

``StampSynchronizer(n, slop, queue, callback)``: feed messages with ``add(i, msg)``; when every input holds a
message and their stamps lie within ``slop`` seconds of each other (``slop=0``: equal stamps), ``callback``
is called with one message per input, in input order. Each input keeps at most ``queue`` messages (keep-last:
the oldest is dropped), so a stalled input never makes memory grow. Messages older than a delivered set are
discarded (``dropped`` counts every message that left a queue without being delivered).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable


def header_stamp_ns(msg) -> int:
    """``msg.header.stamp`` in integer nanoseconds."""
    from msg_adapters.stamps import stamp_to_ns

    return stamp_to_ns(msg.header.stamp)


class StampSynchronizer:
    def __init__(
        self,
        n_inputs: int,
        slop: float = 0.0,
        queue: int = 5,
        callback: Callable | None = None,
        stamp_ns: Callable[[object], int] = header_stamp_ns,
        window: float | None = None,
    ):
        if n_inputs < 1:
            raise ValueError(f"StampSynchronizer needs at least one input, got {n_inputs}")
        if queue < 1:
            raise ValueError(f"StampSynchronizer queue must be >= 1, got {queue}")
        if not slop >= 0:
            raise ValueError(f"StampSynchronizer slop must be >= 0 s, got {slop}")
        if window is not None and not window > 0:
            raise ValueError(f"StampSynchronizer window must be > 0 s, got {window}")
        self.n = int(n_inputs)
        self.window_ns = None if window is None else int(round(float(window) * 1e9))
        self._newest_ns: int | None = None
        self.slop_ns = int(round(float(slop) * 1e9))
        self.queue = int(queue)
        self.callback = callback
        self.stamp_ns = stamp_ns
        self.dropped = 0  # messages discarded without being part of a delivered set
        self.delivered = 0  # sets passed to the callback
        self._queues: list[deque] = [deque() for _ in range(self.n)]
        self._lock = threading.Lock()

    def add(self, i: int, msg) -> None:
        """Add ``msg`` to input ``i``; calls the callback (outside the lock) when it completes a set."""
        if not 0 <= i < self.n:
            raise IndexError(f"input {i} out of range 0..{self.n - 1}")
        t = self.stamp_ns(msg)
        with self._lock:
            self._expire(t)
            q = self._queues[i]
            if len(q) >= self.queue:
                q.popleft()
                self.dropped += 1
            q.append((t, msg))
            match = self._match(i, t)
            if match is not None:
                self._consume(match)
                self.delivered += 1
        if match is not None and self.callback is not None:
            self.callback(*[m for _t, m in match])

    def _expire(self, t: int) -> None:
        """Before a message of stamp ``t`` is queued: drop messages more than the window older than the newest
        stamp seen (``t`` included)."""
        if self.window_ns is None:
            return
        if self._newest_ns is not None and t < self._newest_ns - self.window_ns:
            # the stamps jumped back by more than the window (a new recording, a restarted clock): start afresh
            for q in self._queues:
                self.dropped += len(q)
                q.clear()
            self._newest_ns = t
        if self._newest_ns is None or t > self._newest_ns:
            self._newest_ns = t
        limit = self._newest_ns - self.window_ns
        for q in self._queues:
            while q and q[0][0] < limit:
                q.popleft()
                self.dropped += 1

    def _match(self, i: int, t: int):
        """The set around the new message's stamp ``t``: in each other input the message closest to ``t``;
        valid when the whole set spans at most the slop."""
        picked = []
        for j, q in enumerate(self._queues):
            if not q:
                return None
            if j == i:
                picked.append(q[-1])
                continue
            best = min(q, key=lambda e: abs(e[0] - t))
            picked.append(best)
        stamps = [e[0] for e in picked]
        if max(stamps) - min(stamps) > self.slop_ns:
            return None
        return picked

    def _consume(self, match) -> None:
        """Remove the delivered messages and everything older from each queue."""
        for q, (t_sel, _) in zip(self._queues, match):
            keep = [e for e in q if e[0] > t_sel]
            self.dropped += len(q) - len(keep) - 1  # the selected message is delivered, not dropped
            q.clear()
            q.extend(keep)

    def pending(self) -> list[int]:
        """Queued message count per input."""
        with self._lock:
            return [len(q) for q in self._queues]

    def clear(self) -> None:
        with self._lock:
            for q in self._queues:
                self.dropped += len(q)
                q.clear()
