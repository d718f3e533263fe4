"""Console overlays (issue 30 item 2): the text, boxes and status bars a robot console or video recorder burns
into the picture ("EXCESSIVE FORCE IS BEING APPLIED TO THE ARM", a date stamp, a status bar along the bottom).
ROS-free, arrays in, arrays out: ``OverlayDetector(OverlayConfig()).update(left, right) -> (H, W) bool``
(True = overlay); stateful, one detector per camera stream.

An overlay is drawn at the same pixels of both views, so it sits at zero disparity, and it has hard edges.
Tissue in a laparoscope is 3-30 cm away: 10-100+ px of disparity at 640 px, so a textured patch of tissue
never looks the same in both views at the same pixel; a textureless patch looks the same anywhere and says
nothing. A pixel is an overlay candidate in a frame when, over a 5x5 window of the working image (area-decimated
to ``working_width``):

* the left image is textured along its rows: the mean horizontal gradient |d/dx| is at least ``edge_level``
  (horizontal stripes, a shaft seen side-on, match at any disparity and say nothing);
* the right image is textured alike there (within 30 %) and matches it at the same pixel, within
  +-``max_shift`` px horizontally and +-1 px vertically (a recording rectified after the overlay was burned in
  moves it a little): the mean absolute difference is below ``match_ratio`` of that texture.

Without a right image (appearance only) the candidates are the console colours (saturation above 0.5 with green
or blue above red: no tissue hue; brighter than 60) and pure white text (>= 245, channels within 8) whose patch
did not change since the previous frame.

A pixel is an overlay once it has been a candidate ``frames`` frames more often than not (a counter that rises
by one on a candidate frame and falls by one otherwise: a blinking or changing digit keeps its place), and stays
one until the counter falls below again. The persistent pixels are closed over 3x3 (a glyph's strokes and a
box's flat inside join their edges) and grown by one working pixel (anti-aliased edges), then brought to the
image's size. The overlay costs ~1 ms per 640x512 pair.

Failure cases: an overlay drawn at different places in the two views (a 3D console's depth-placed text) has a
disparity of its own and is not found; a flat overlay box without text is found along its edges and filled only
where the 3x3 closing reaches; a still camera over a repetitive texture whose period equals its disparity
within max_shift would match at zero disparity (not seen in tissue). A scope's circular field stop, imaged at
the same pixels by both cameras, is found as an overlay along its edge, which a pipeline that ignores the
picture's border wants anyway.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..params import param, validate
from ..working_resolution import decimation


@dataclass
class OverlayConfig:
    """Console overlay detector (lapnav.instruments.overlay.OverlayDetector)."""

    working_width: int = param(
        320, "the cues are computed on the image area-decimated by width // this; 0 = at the image's size", unit="px"
    )
    frames: int = param(
        5,
        "frames a pixel must have been a candidate (more often than not) to be an overlay",
        unit="frames",
        range=(1, 1000),
    )
    edge_level: float = param(
        12.0,
        "a 5x5 patch is textured when its mean horizontal gradient |d/dx| (grey levels per working pixel) is at "
        "least this",
        unit="grey levels",
        range=(0.0, 255.0),
    )
    match_ratio: float = param(
        0.2,
        "the right view matches a textured patch at zero disparity when the mean absolute difference there is "
        "below this share of its texture",
        range=(0.0, 10.0),
    )
    fill_level: float = param(
        2.5,
        "within an overlay line's bounding box, pixels whose two views differ by less than this (3x3 mean) at "
        "the same pixel are overlay too (its flat parts)",
        unit="grey levels",
        range=(0.0, 255.0),
    )
    fill_dark: float = param(
        12.0, "the fill does not pass through pixels darker than this (unlit)", unit="grey levels", range=(0.0, 255.0)
    )
    max_shift: int = param(
        2, "horizontal tolerance of 'zero disparity' (+-1 px vertically too)", unit="px", range=(0, 16)
    )

    def __post_init__(self):
        validate(self)


class OverlayDetector:
    """Console overlay pixels of a camera stream (see the module docstring)."""

    def __init__(self, cfg: OverlayConfig | None = None):
        self.cfg = cfg or OverlayConfig()
        self._count: np.ndarray | None = None
        self._prev: np.ndarray | None = None
        self._same: np.ndarray | None = None
        self._lit: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the history (a new stream)."""
        self._count = self._prev = None

    def update(self, left: np.ndarray, right: np.ndarray | None = None) -> np.ndarray:
        """The overlay mask (bool, the image's size) after this frame. ``left``, ``right``: rectified uint8 RGB
        (or grey) images of one stereo pair; ``right`` None = appearance only."""
        cfg = self.cfg
        H, W = left.shape[:2]
        k = decimation(W, cfg.working_width)
        small = _small(left, k)
        gray = _gray(small)
        self._same = None
        if right is not None:
            if right.shape[:2] != left.shape[:2]:
                raise ValueError(f"right image is {right.shape[1]}x{right.shape[0]}, the left {W}x{H}")
            R = _gray(_small(right, k))
            cand = self._zero_disparity(gray, R)
            self._same = cv2.blur(cv2.absdiff(gray, R), (3, 3)) < cfg.fill_level
            self._lit = (gray >= cfg.fill_dark).astype(np.uint8)
        else:
            cand = self._console_colours(small, gray)
        self._prev = gray
        if self._count is None or self._count.shape != cand.shape:
            self._count = np.zeros(cand.shape, np.int16)
        cap = np.int16(2 * cfg.frames)
        self._count = np.clip(self._count + np.where(cand, 1, -1).astype(np.int16), 0, cap)
        ov = (self._count >= cfg.frames).astype(np.uint8)
        if not ov.any():
            return np.zeros((H, W), bool)
        ov = cv2.dilate(cv2.morphologyEx(ov, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)), np.ones((3, 3), np.uint8))
        if self._same is not None:
            ov |= self._fill(ov)
        if k > 1:
            ov = cv2.resize(ov, (W, H), interpolation=cv2.INTER_NEAREST)
        return ov > 0

    def _fill(self, ov: np.ndarray) -> np.ndarray:
        """The flat parts of the overlays found (a box's inside, a bar between its words): the pixels whose two
        views are the same at the same pixel (3x3 mean absolute difference below fill_level) in solid 5x5 blocks
        connected to an overlay found, grown back by 2 px. Unlit pixels (below fill_dark: a video's black frame,
        what rectification leaves black, the same in both views) are not passed through: a flood would reach
        flat parts of the scene (a shaft) from there."""
        same = self._same.astype(np.uint8)
        solid = (
            cv2.erode(same, np.ones((5, 5), np.uint8)) & self._lit
        )  # flat overlay parts are solid, tissue's speckled
        n, lab = cv2.connectedComponents(solid | ov, connectivity=4)
        hit = np.zeros(n, bool)
        hit[np.unique(lab[ov > 0])] = True
        hit[0] = False
        return cv2.dilate(hit[lab].astype(np.uint8), np.ones((5, 5), np.uint8)) & same

    def _zero_disparity(self, L: np.ndarray, R: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        # horizontal texture only: a disparity shifts along rows, so a patch of horizontal stripes (a shaft seen
        # side-on, a bar's upper edge) matches at any disparity and says nothing
        texture = cv2.blur(np.abs(cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=1)), (5, 5))
        # ... and the right view textured alike at the same pixel (an edge of the left view next to a flat region
        # matches a flat right view in a window that straddles it)
        texture_r = cv2.blur(np.abs(cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=1)), (5, 5))
        alike = cv2.min(texture, texture_r) >= 0.7 * cv2.max(texture, texture_r)
        best = None
        pad = cfg.max_shift + 1
        Rp = cv2.copyMakeBorder(R, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        h, w = L.shape
        for dy in (-1, 0, 1):
            for dx in range(-cfg.max_shift, cfg.max_shift + 1):
                Rs = Rp[pad + dy : pad + dy + h, pad + dx : pad + dx + w]
                d = cv2.blur(cv2.absdiff(L, Rs), (5, 5))
                best = d if best is None else np.minimum(best, d)
        return (texture >= cfg.edge_level) & alike & (best < cfg.match_ratio * texture)

    def _console_colours(self, small: np.ndarray, gray: np.ndarray) -> np.ndarray:
        if small.ndim == 2:
            return np.zeros(gray.shape, bool)
        r, g, b = cv2.split(small.astype(np.float32))
        V = cv2.max(cv2.max(r, g), b)
        m = cv2.min(cv2.min(r, g), b)
        colour = ((V - m) > 0.5 * V) & (V > 60) & ((g > r) | (b > r))
        white = (V >= 245) & ((V - m) <= 8)
        if self._prev is None or self._prev.shape != gray.shape:
            return np.zeros(gray.shape, bool)
        still = cv2.blur(cv2.absdiff(gray, self._prev), (5, 5)) < 4.0
        return (colour | white) & still


def _small(img: np.ndarray, k: int) -> np.ndarray:
    if k == 1:
        return img
    h, w = img.shape[:2]
    return cv2.resize(img, (max(w // k, 1), max(h // k, 1)), interpolation=cv2.INTER_AREA)


def _gray(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    return g.astype(np.float32)
