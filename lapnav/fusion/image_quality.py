"""Degraded images (a blur burst, defocus, smoke, a smeared lens), detected from the frame itself against the
recent tracked frames, before the frame is tracked or fused.

The measure is the frame's FINE DETAIL: the contrast of the finest band of its Laplacian pyramid relative to the
next coarser band,

    detail = std(g0 - up(g1)) / std(g1 - up(g2)),   g1 = pyrDown(g0), g2 = pyrDown(g1),

over the grey image ``g0`` (fusion's working resolution) less a border. It is a ratio of two bands of the same
image, so it does not change with the gain or the exposure; for the roughly 1/f spectra of tissue texture it
hardly changes with the distance to the tissue either (the scale of the view), while any blur removes the finest
band before the coarser one fades. The model (whose colours a fused blurred frame would soften) is not used.

A frame is degraded when its detail is below ``min_ratio`` x the median detail of the last ``history``
accepted frames (tracked, or the map's first). Slow changes (approach, other tissue) move that median. A lasting
change is not a burst: after ``rebase_after`` degraded frames in a row, the reference is dropped and the next frame
is judged by the other checks alone. That frame comes after a gap, so relocalization must confirm its pose. Its
level then becomes the new reference.
"""

from __future__ import annotations

import cv2
import numpy as np


def fine_detail(gray: np.ndarray, border: int = 8) -> float:
    """The fine-detail ratio of a float grey image (H, W): std of the finest Laplacian-pyramid band over that of
    the next band, without ``border`` px at the edges (level 0) and half of that at level 1; nan when the image is
    too small or flat."""
    g0 = np.ascontiguousarray(gray, dtype=np.float32)
    h, w = g0.shape[:2]
    if min(h, w) < 8 * border or min(h, w) < 32:
        return float("nan")
    g1 = cv2.pyrDown(g0)
    g2 = cv2.pyrDown(g1)
    b0 = g0 - cv2.pyrUp(g1, dstsize=(w, h))
    b1 = g1 - cv2.pyrUp(g2, dstsize=(g1.shape[1], g1.shape[0]))
    m0, m1 = border, max(1, border // 2)
    e0 = float(b0[m0:-m0, m0:-m0].std())
    e1 = float(b1[m1:-m1, m1:-m1].std())
    return e0 / e1 if e1 > 0 else float("nan")


class DetailMonitor:
    """The fine detail of the recent accepted frames, and the judgement of a new one against it."""

    def __init__(self, min_ratio: float, history: int = 10, rebase_after: int = 30, min_history: int = 3):
        self.min_ratio = float(min_ratio)
        self.history = int(history)
        self.rebase_after = int(rebase_after)
        self.min_history = int(min_history)
        self.reset()

    def reset(self) -> None:
        self._values: list[float] = []
        self._degraded = 0  # degraded frames in a row

    @property
    def reference(self) -> float:
        """Median detail of the last accepted frames (nan before ``min_history`` of them)."""
        return float(np.median(self._values)) if len(self._values) >= self.min_history else float("nan")

    def judge(self, detail: float) -> tuple[float, str | None]:
        """(detail / reference, why the frame is degraded or None). A frame with no reference yet, or a nan
        detail, is not judged (ratio nan, None). Off when ``min_ratio`` <= 0."""
        ref = self.reference
        if self.min_ratio <= 0 or not np.isfinite(ref) or not np.isfinite(detail) or ref <= 0:
            return float("nan"), None
        ratio = float(detail) / ref
        if ratio >= self.min_ratio:
            self._degraded = 0
            return ratio, None
        if self.rebase_after > 0 and self._degraded >= self.rebase_after:
            # a lasting change, not a burst: judged by the other checks alone; this level becomes the reference
            self._values.clear()
            self._degraded = 0
            return ratio, None
        self._degraded += 1
        return ratio, f"image degraded (blur): fine detail {ratio:.2f} of the recent frames' < {self.min_ratio:.2f}"

    def accept(self, detail: float) -> None:
        """A frame was tracked (or started the map): its detail joins the reference."""
        if np.isfinite(detail):
            self._values.append(float(detail))
            del self._values[: -self.history]
        self._degraded = 0
