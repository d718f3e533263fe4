"""Console overlays burned into a stereo pair, as a robot console or a video recorder draws them (issue 30): a
status bar along the bottom edge with its labels, a warning box with text, and a date stamp whose seconds
change; drawn at the same pixels of both views (zero disparity). ``burn_overlays(image, t) -> (image, mask)``:
the image with the overlays and their exact mask (True = drawn), for the overlay detector's tests and benches
(lapnav.instruments.overlay)."""

from __future__ import annotations

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX


def burn_overlays(image: np.ndarray, t: float = 0.0, warning: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``image`` (HxWx3 uint8 RGB) with the overlays drawn, and their mask (HxW bool). ``t`` (s): the date stamp's
    clock; ``warning``: draw the warning box. Sizes scale with the image's width (640 px reference)."""
    im = np.ascontiguousarray(image).copy()
    h, w = im.shape[:2]
    m = np.zeros((h, w), np.uint8)
    s = w / 640.0
    th = max(1, int(round(s)))

    def box(x0, y0, x1, y1, colour):
        cv2.rectangle(im, (x0, y0), (x1, y1), colour, -1)
        cv2.rectangle(m, (x0, y0), (x1, y1), 255, -1)

    def text(txt, x, y, scale, colour, thick):
        cv2.putText(im, txt, (x, y), FONT, scale, colour, thick, cv2.LINE_AA)
        cv2.putText(m, txt, (x, y), FONT, scale, 255, thick, cv2.LINE_AA)

    box(0, h - int(28 * s), w - 1, h - 1, (20, 20, 20))
    text("ARM 1  ARM 2  CAMERA  ENERGY", int(10 * s), h - int(9 * s), 0.5 * s, (230, 230, 230), th)
    if warning:
        box(int(120 * s), int(40 * s), int(520 * s), int(80 * s), (200, 170, 20))
        text("EXCESSIVE FORCE IS BEING APPLIED", int(130 * s), int(66 * s), 0.55 * s, (10, 10, 10), th)
    secs = int(t) % 60
    text(f"2026-12-24 10:31:{secs:02d}", int(w - 230 * s), int(20 * s), 0.5 * s, (255, 255, 255), th)
    return im, m > 0
