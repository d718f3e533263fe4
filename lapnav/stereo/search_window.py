"""A disparity search window that follows the scene from frame to frame (``DepthConfig.search_track``).

The camera's depth range (``min_depth`` .. ``max_depth``, 2-20 cm by default) spans ~100 px of disparity at
640x512, while the tissue in view spans far less (16-50 px on the real-texture flights, 33-43 px on the
procedural ones). A semi-global matcher's work grows with the number of disparities searched, so matching
each frame over the range the previous frames actually saw, widened by ``search_margin`` px at both ends,
roughly halves the matching time.

What keeps it honest (nothing outside the window is silently answered wrong):

- an answer within ``EDGE_TOLERANCE`` px of a narrowed bound may belong to a surface beyond it (a matcher's
  cost minimum piles up at the end of its range): such pixels are left out (confidence 0);
- a surface whose disparity lies beyond the window may also be answered consistently and wrongly inside it
  (the matcher's smoothness carries the surroundings over it): lapnav.stereo.confidence's photo-consistency
  check leaves such answers out (their left and right windows do not correlate);
- when more than ``search_edge_share`` of the answers are left out by either check, the frame is matched
  again over the camera's whole range (one extra matching on such a frame) and that answer is published;
- every ``search_refresh``-th frame searches the whole range (a surface that appears beyond the window,
  an instrument close to the lens, is picked up within that many frames even when it leaves no edge
  answers);
- the first frame, a frame after a camera change, and a frame after one with too few confident answers
  (``MIN_ANSWERED`` of the image) search the whole range.

The window is taken from the confident answers (``confidence >= min_confidence``) only: the matcher's
answers on black, out-of-view or saturated regions (which lapnav.stereo.confidence leaves out) would
otherwise stretch it to the whole range.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

EDGE_TOLERANCE = 1.5  # px: an answer this close to a narrowed bound may lie beyond it
MIN_ANSWERED = 0.01  # share of the image that must be answered with confidence to narrow the next search
QUANTUM = 4  # px: window bounds rounded outwards to multiples of this (fewer matcher set-ups)
SAMPLE = 2  # px: the window is learned from every SAMPLE-th row and column
TAIL = 0.1  # percent: the window spans the [TAIL, 100 - TAIL] percentiles of the answers


@dataclass
class Window:
    lo: float  # px: disparity interval to search
    hi: float
    low_open: bool  # lo lies above the camera's smallest disparity (answers near it are doubtful)
    high_open: bool  # hi lies below the camera's largest disparity
    full: bool  # the camera's whole range


class SearchWindow:
    """Which disparities to search next, from the confident answers of the frames before. Thread-safe: the
    estimators of several depth workers may share one (each frame takes the window the frames finished before
    it left)."""

    SAMPLE = SAMPLE

    def __init__(self, margin: float, refresh: int, edge_share: float):
        if margin < 0 or refresh < 0 or not 0 <= edge_share <= 1:
            raise ValueError("need search_margin >= 0, search_refresh >= 0 and search_edge_share in [0, 1]")
        self.margin = float(margin)
        self.refresh = int(refresh)
        self.edge_share = float(edge_share)
        self._key = None
        self._next: tuple[float, float] | None = None  # None: the whole range next
        self._since_full = 0
        self.frames = 0  # statistics (diagnostics, benches)
        self.full_frames = 0
        self.resets = 0  # full-range frames forced by answers at a narrowed bound
        self.last: Window | None = None
        self._lock = threading.Lock()

    def window(self, d_min: float, d_max: float, key=None) -> Window:
        """The interval to search for the next frame of a camera whose whole range is [d_min, d_max] px
        (``key`` identifies the camera: a change starts over with the whole range)."""
        with self._lock:
            return self._window(d_min, d_max, key)

    def _window(self, d_min: float, d_max: float, key) -> Window:
        if key != self._key:
            self._key, self._next = key, None
        self.frames += 1
        due = self.refresh > 0 and self._since_full + 1 >= self.refresh
        if self._next is None or due:
            w = Window(d_min, d_max, False, False, True)
        else:
            lo = max(d_min, self._next[0])
            hi = min(d_max, self._next[1])
            if hi - lo < 1.0:
                w = Window(d_min, d_max, False, False, True)
            else:
                w = Window(lo, hi, lo > d_min, hi < d_max, lo <= d_min and hi >= d_max)
        if w.full:
            self.full_frames += 1
            self._since_full = 0
        else:
            self._since_full += 1
        self.last = w
        return w

    @staticmethod
    def edge_bounds(w: Window | None, searched: tuple[float, float]) -> tuple[float, float]:
        """(lo, hi) px: an answer at or below lo or at or above hi lies within EDGE_TOLERANCE px of an open
        bound of ``w`` (``edge_pixels``); -inf / inf for a closed bound."""
        if w is None or w.full:
            return -math.inf, math.inf
        return (
            searched[0] + EDGE_TOLERANCE if w.low_open else -math.inf,
            searched[1] - EDGE_TOLERANCE if w.high_open else math.inf,
        )

    @staticmethod
    def edge_pixels(w: Window | None, disparity: np.ndarray, searched: tuple[float, float]) -> np.ndarray:
        """(H, W) bool: answers within EDGE_TOLERANCE px of an open bound of the window ``w`` (``searched``: the
        interval the matcher really searched, which may be wider than the window)."""
        out = np.zeros(disparity.shape, bool)
        if w is None or w.full:
            return out
        with np.errstate(invalid="ignore"):
            if w.low_open:
                out |= disparity <= searched[0] + EDGE_TOLERANCE
            if w.high_open:
                out |= disparity >= searched[1] - EDGE_TOLERANCE
        return out

    def too_doubtful(self, doubtful: int, answers: int) -> bool:
        """More than ``edge_share`` of a frame's ``answers`` are ``doubtful`` (left out at an open bound or as
        not photo-consistent)."""
        return doubtful > self.edge_share * answers

    def retry(self, d_min: float, d_max: float) -> Window:
        """The whole range, for the frame whose narrowed search was too doubtful (counted in ``resets``)."""
        with self._lock:
            self.resets += 1
            self.full_frames += 1
            self._since_full = 0
            self.last = Window(d_min, d_max, False, False, True)
            return self.last

    def update(self, disparity: np.ndarray, confident: np.ndarray, doubtful: bool, sampled: bool = False) -> None:
        """Learn the next window from this frame: ``disparity`` (px) where ``confident`` (bool) holds, at every
        ``SAMPLE``-th row and column (``sampled``: the caller passes that sample already); when the frame was
        ``doubtful`` (``too_doubtful``), the next frame searches the whole range."""
        nxt = None
        if not doubtful:
            s = 1 if sampled else SAMPLE
            d = disparity[::s, ::s]
            v = d[confident[::s, ::s]]
            v = v[np.isfinite(v)]
            if v.size >= MIN_ANSWERED * d.size:
                lo, hi = np.percentile(v, [TAIL, 100.0 - TAIL])
                lo = QUANTUM * math.floor((lo - self.margin) / QUANTUM)
                hi = QUANTUM * math.ceil((hi + self.margin) / QUANTUM)
                nxt = (max(0.0, float(lo)), float(hi))
        with self._lock:
            self._next = nxt
