"""Latest left/right camera_info of a node, turned into a StereoCamera once per change.

Every message is validated before it is acted on: a malformed one (NaN or zero intrinsics, wrong sizes, an
unsupported distortion model) is dropped and logged, and the camera in use is kept. A message that differs from
the camera in use becomes the new calibration only after ``confirm`` consecutive identical messages (a one-off
glitch followed by the unchanged calibration changes nothing); ``version`` bumps on every accepted change.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import msg_adapters as ma
from lapnav.camera import StereoCamera
from lapnav.errors import LapnavError


class CameraInfoCache:
    def __init__(
        self,
        need_right: bool = True,
        confirm: int = 1,
        on_drop: Callable[[str, str], None] | None = None,
        log: Callable[[str], None] | None = None,
    ):
        """``confirm``: consecutive identical messages needed before a changed calibration is used (the first
        calibration is used at once). ``on_drop(what, why)``: called for a malformed message (default: a logging
        warning); ``log``: informational lines (a pending or accepted change)."""
        self.need_right = need_right
        self.confirm = max(1, int(confirm))
        self._on_drop = on_drop or (lambda what, why: logging.getLogger("lapnav").warning(f"dropped {what}: {why}"))
        self._log = log or logging.getLogger("lapnav").info
        self._msgs = {"left": None, "right": None}
        self._pending = {"left": None, "right": None}  # (candidate message, consecutive count)
        self._camera: StereoCamera | None = None
        self._build = threading.Lock()  # camera() may be called from the executor and a worker thread at once
        self.version = 0  # bumps when the calibration changes
        self.dropped = 0
        self.last_change = ""  # why the last accepted change happened (for the node's log)

    def set_left(self, msg) -> None:
        self._offer("left", msg)

    def set_right(self, msg) -> None:
        self._offer("right", msg)

    def _offer(self, side: str, msg) -> None:
        try:
            ma.camera_info_to_model(msg)
        except (LapnavError, ValueError) as e:
            self.dropped += 1
            self._on_drop(f"{side} camera_info", f"{e} (keeping the calibration in use)")
            return
        cur = self._msgs[side]
        if cur is not None and not _differs(cur, msg):
            if self._pending[side] is not None:
                self._log(f"{side} camera_info back to the calibration in use: the differing one is ignored")
            self._pending[side] = None
            return
        if cur is not None and self.confirm > 1:
            cand = self._pending[side]
            n = cand[1] + 1 if cand is not None and not _differs(cand[0], msg) else 1
            self._pending[side] = (msg, n)
            if n < self.confirm:
                if n == 1:
                    self._log(
                        f"{side} camera_info differs from the calibration in use: it is used after "
                        f"{self.confirm} consistent messages"
                    )
                return
        self._pending[side] = None
        self._msgs[side] = msg
        self._camera = None
        if cur is not None:
            self.last_change = (
                f"{side} camera_info changed (confirmed by {self.confirm} consistent message"
                f"{'s' if self.confirm > 1 else ''})"
            )

    def camera(self) -> StereoCamera | None:
        """The stereo model, or None while camera_info is missing (AdapterError if left and right disagree). Built
        once per change, whichever thread asks first (``version`` bumps once)."""
        cam = self._camera
        if cam is not None:
            return cam
        with self._build:
            if self._camera is None:
                left, right = self._msgs["left"], self._msgs["right"]
                if left is None or (self.need_right and right is None):
                    return None
                self._camera = ma.stereo_from_infos(left, right if self.need_right else None)
                self.version += 1
            return self._camera

    def missing(self) -> str:
        parts = [
            n
            for n, m in (("left", self._msgs["left"]), ("right", self._msgs["right"] if self.need_right else 1))
            if m is None
        ]
        return " and ".join(parts) + " camera_info not received yet"


def _differs(a, b) -> bool:
    return (a.width, a.height, tuple(a.k), tuple(a.d), tuple(a.r), tuple(a.p)) != (
        b.width,
        b.height,
        tuple(b.k),
        tuple(b.d),
        tuple(b.r),
        tuple(b.p),
    )
