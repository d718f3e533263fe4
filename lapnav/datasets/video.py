"""Stereo video as recorders write it -> stereo frames (what ``lapnav import-video`` writes into an input bag).

Layouts: ``side-by-side`` (one file, left | right: a da Vinci recorder, SurgT), ``top-bottom`` (one file, left over
right: SCARED's rgb.mp4) or ``two-files`` (a left and a right video, read in step). Decoding is OpenCV's (FFmpeg);
stamps are the container's presentation times of the left stream (CAP_PROP_POS_MSEC), from ``start`` to ``end``
seconds, every ``step``-th frame. The frames are raw (as recorded): the calibration gives the camera_info (D, R, P),
so rectify_node / run-bag rectify them as any raw input bag. A frame the decoder cannot read ends the video
(a truncated file) with what came before; a video that yields no frame at all is an InputError naming the file.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..frames import StereoFrame

LAYOUTS = ("side-by-side", "top-bottom", "two-files")


@dataclass
class VideoConfig:
    layout: str = "side-by-side"
    start: float = 0.0  # s: first frame at or after this presentation time
    end: float | None = None  # s: frames before this time (None: to the end)
    step: int = 1  # every step-th frame

    def __post_init__(self):
        if self.layout not in LAYOUTS:
            raise InputError(f"video layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if not (np.isfinite(self.start) and self.start >= 0):
            raise InputError(f"--start must be >= 0 s, got {self.start}")
        if self.end is not None and not self.end > self.start:
            raise InputError(f"--end must be after --start ({self.start} s), got {self.end}")
        if int(self.step) < 1:
            raise InputError(f"--step must be >= 1, got {self.step}")


class _Stream:
    def __init__(self, path: Path):
        if not path.is_file():
            raise InputError(f"{path}: no such video file")
        self.path = path
        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise InputError(f"{path}: not a video OpenCV can decode")
        self.fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.size = (int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))

    def read(self) -> tuple[float, np.ndarray] | None:
        """(presentation time s, BGR frame) of the next frame, or None at the end."""
        ok, img = self.cap.read()
        if not ok or img is None:
            return None
        t = float(self.cap.get(cv2.CAP_PROP_POS_MSEC)) / 1e3
        return t, img

    def close(self) -> None:
        self.cap.release()


class StereoVideo:
    """The frames of a stereo recording (``paths``: one file, or left and right for ``two-files``)."""

    def __init__(self, paths: list[str | os.PathLike], cfg: VideoConfig):
        self.cfg = cfg
        self.paths = [Path(p) for p in paths]
        want = 2 if cfg.layout == "two-files" else 1
        if len(self.paths) != want:
            raise InputError(
                f"layout {cfg.layout} takes {want} video file{'s' if want > 1 else ''}, got {len(self.paths)}"
            )
        self.streams = [_Stream(p) for p in self.paths]
        w, h = self.streams[0].size
        if cfg.layout == "side-by-side":
            if w % 2:
                raise InputError(f"{self.paths[0]}: {w} px wide: a side-by-side video needs an even width")
            self.view_size = (w // 2, h)
        elif cfg.layout == "top-bottom":
            if h % 2:
                raise InputError(f"{self.paths[0]}: {h} px high: a top-bottom video needs an even height")
            self.view_size = (w, h // 2)
        else:
            if self.streams[1].size != (w, h):
                raise InputError(
                    f"{self.paths[1]}: {self.streams[1].size[0]}x{self.streams[1].size[1]}, the left video "
                    f"{w}x{h}: the views must have one size"
                )
            self.view_size = (w, h)

    @property
    def fps(self) -> float:
        return self.streams[0].fps

    def expected_frames(self) -> int:
        """Frames the range and step select, from the container's count and rate (an estimate for a bar)."""
        n, fps = self.streams[0].count, self.fps
        if n <= 0 or fps <= 0:
            return 0
        first = int(np.ceil(self.cfg.start * fps))
        last = n if self.cfg.end is None else min(n, int(np.ceil(self.cfg.end * fps)))
        return max(0, -(-(last - first) // int(self.cfg.step)))

    def _views(self) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        while True:
            a = self.streams[0].read()
            if a is None:
                return
            t, img = a
            if self.cfg.layout == "two-files":
                b = self.streams[1].read()
                if b is None:
                    return
                left, right = img, b[1]
            elif self.cfg.layout == "side-by-side":
                w = self.view_size[0]
                left, right = img[:, :w], img[:, w:]
            else:
                h = self.view_size[1]
                left, right = img[:h], img[h:]
            yield t, left, right

    def frames(self) -> Iterator[StereoFrame]:
        """RGB stereo frames in the range, every step-th, stamped with the container's time (s from 0)."""
        k = n = 0
        try:
            for t, left, right in self._views():
                if t < self.cfg.start - 1e-6:
                    continue
                if self.cfg.end is not None and t >= self.cfg.end - 1e-6:
                    break
                if k % int(self.cfg.step) == 0:
                    yield StereoFrame(
                        t,
                        cv2.cvtColor(np.ascontiguousarray(left), cv2.COLOR_BGR2RGB),
                        cv2.cvtColor(np.ascontiguousarray(right), cv2.COLOR_BGR2RGB),
                        index=n,
                    )
                    n += 1
                k += 1
        finally:
            for s in self.streams:
                s.close()
        if n == 0:
            raise InputError(f"{self.paths[0]}: no frame in the range {self.cfg.start}..{self.cfg.end} s")


def row_error(camera, left: np.ndarray, right: np.ndarray, max_features: int = 2000) -> tuple[float, int]:
    """(median |y_left - y_right| px, matches) of SIFT matches between a raw pair after rectification with
    ``camera``: how well the calibration rectifies (a fraction of a pixel for a good one)."""
    (m1x, m1y), (m2x, m2y) = camera.rectify_maps()
    L = cv2.remap(left, m1x, m1y, cv2.INTER_LINEAR)
    R = cv2.remap(right, m2x, m2y, cv2.INTER_LINEAR)
    sift = cv2.SIFT_create(max_features)
    gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) if x.ndim == 3 else x for x in (L, R))
    kl, dl = sift.detectAndCompute(gl, None)
    kr, dr = sift.detectAndCompute(gr, None)
    if dl is None or dr is None or len(kl) < 8 or len(kr) < 8:
        return float("nan"), 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dl, dr, k=2)
    dy = []
    for p in pairs:
        if len(p) == 2 and p[0].distance < 0.7 * p[1].distance:
            a, b = kl[p[0].queryIdx].pt, kr[p[0].trainIdx].pt
            if a[0] - b[0] > 0:  # a positive disparity: the same point, not a repeated texture elsewhere
                dy.append(abs(a[1] - b[1]))
    return (float(np.median(dy)) if dy else float("nan")), len(dy)
