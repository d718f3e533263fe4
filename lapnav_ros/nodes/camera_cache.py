"""Latest left/right camera_info of a node, turned into a StereoCamera once per change."""
from __future__ import annotations

import msg_adapters as ma
from lapnav.camera import StereoCamera


class CameraInfoCache:
    def __init__(self, need_right: bool = True):
        self.need_right = need_right
        self._left = self._right = None
        self._camera: StereoCamera | None = None
        self.version = 0          # bumps when the calibration changes

    def set_left(self, msg) -> None:
        if self._left is None or _differs(self._left, msg):
            self._left = msg
            self._camera = None

    def set_right(self, msg) -> None:
        if self._right is None or _differs(self._right, msg):
            self._right = msg
            self._camera = None

    def camera(self) -> StereoCamera | None:
        """The stereo model, or None while camera_info is missing (AdapterError if it is malformed)."""
        if self._camera is None:
            if self._left is None or (self.need_right and self._right is None):
                return None
            self._camera = ma.stereo_from_infos(self._left, self._right)
            self.version += 1
        return self._camera

    def missing(self) -> str:
        parts = [n for n, m in (("left", self._left), ("right", self._right if self.need_right else 1)) if m is None]
        return " and ".join(parts) + " camera_info not received yet"


def _differs(a, b) -> bool:
    return (a.width, a.height, tuple(a.k), tuple(a.d), tuple(a.r), tuple(a.p)) != \
        (b.width, b.height, tuple(b.k), tuple(b.d), tuple(b.r), tuple(b.p))
