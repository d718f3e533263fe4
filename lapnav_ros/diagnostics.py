"""What a node reports on /diagnostics (~1 Hz): input and processed rates, drops by cause, latency, state.

``NodeStats`` is fed by the node (``received``, ``processed``, ``dropped``, ``set_state``) from any thread;
``snapshot()`` returns the rates since the previous snapshot, latency and service time (p50/max) over the last
``RECENT`` processed inputs, and running totals.
Drop causes: ``stale`` (a newer input replaced it before the stage was free), ``unmatched`` (no partner message
within the stamp window), ``invalid`` (a bad message, logged with its reason).
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

OK, WARN, ERROR = 0, 1, 2
DROP_KINDS = ("stale", "unmatched", "invalid", "no_camera_info")  # no_camera_info: input before its calibration
RECENT = 100  # latency figures are over this many most recent processed inputs


class NodeStats:
    def __init__(self):
        self._lock = threading.Lock()
        self._t_last = time.monotonic()
        self.inputs: dict[str, int] = {}
        self.processed_total = 0
        self.drops = {k: 0 for k in DROP_KINDS}
        self._in_window: dict[str, int] = {}
        self._proc_window = 0
        self._lat: deque = deque(maxlen=RECENT)  # ms from the complete input to the end of its processing
        self._run: deque = deque(maxlen=RECENT)  # ms of processing
        self.level, self.state = OK, "waiting for input"
        self.extra: dict[str, str] = {}

    def received(self, topic: str) -> None:
        with self._lock:
            self.inputs[topic] = self.inputs.get(topic, 0) + 1
            self._in_window[topic] = self._in_window.get(topic, 0) + 1

    def processed(self, wait_ms: float, run_ms: float) -> None:
        with self._lock:
            self.processed_total += 1
            self._proc_window += 1
            self._lat.append(wait_ms + run_ms)
            self._run.append(run_ms)

    def dropped(self, kind: str, n: int = 1) -> None:
        if n <= 0:
            return
        with self._lock:
            self.drops[kind] = self.drops.get(kind, 0) + int(n)

    def set_state(self, level: int, state: str, values: dict[str, str] | None = None) -> None:
        """The node's state (level OK/WARN/ERROR, message) and optional extra key/values for /diagnostics."""
        with self._lock:
            self.level, self.state = int(level), str(state)
            if values is not None:
                self.extra = dict(values)

    def snapshot(self) -> dict:
        """Figures of the interval since the previous snapshot and totals; resets the interval."""
        with self._lock:
            now = time.monotonic()
            dt = max(now - self._t_last, 1e-6)
            lat = np.asarray(self._lat) if self._lat else None
            run = np.asarray(self._run) if self._run else None
            run_max = float(run.max()) if run is not None else float("nan")
            out = {
                "interval_s": dt,
                "input_hz": {t: n / dt for t, n in self._in_window.items()},
                "processed_hz": self._proc_window / dt,
                "received": dict(self.inputs),
                "processed": self.processed_total,
                "drops": dict(self.drops),
                "latency_p50_ms": float(np.median(lat)) if lat is not None else float("nan"),
                "latency_max_ms": float(lat.max()) if lat is not None else float("nan"),
                "service_p50_ms": float(np.median(run)) if run is not None else float("nan"),
                "service_max_ms": run_max,
                "level": self.level,
                "state": self.state,
                "extra": dict(self.extra),
            }
            self._t_last = now
            self._in_window = {t: 0 for t in self._in_window}
            self._proc_window = 0
            return out


def status_values(snap: dict) -> dict[str, str]:
    """The snapshot as the flat key/value strings of a DiagnosticStatus."""
    v = {f"input_hz {t}": f"{hz:.2f}" for t, hz in sorted(snap["input_hz"].items())}
    v.update(
        {
            "processed_hz": f"{snap['processed_hz']:.2f}",
            "processed": str(snap["processed"]),
            "latency_p50_ms": f"{snap['latency_p50_ms']:.1f}",
            "latency_max_ms": f"{snap['latency_max_ms']:.1f}",
            "service_p50_ms": f"{snap['service_p50_ms']:.1f}",
            "service_max_ms": f"{snap['service_max_ms']:.1f}",
            "state": snap["state"],
        }
    )
    v.update({f"received {t}": str(n) for t, n in sorted(snap["received"].items())})
    v.update({f"drops_{k}": str(n) for k, n in sorted(snap["drops"].items())})
    v.update(snap.get("extra", {}))
    return v
